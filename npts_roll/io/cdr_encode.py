"""Encoding CDR_LE messages from byte templates, in batches (whole-array numpy) or one at a time.

A template is one message laid out with fixed sizes (the frame id and joint names are fixed);
per message only the stamp and the float64 runs change. The batch encoders return a list of
``bytes`` or, faster for the bag writer, one :class:`PackedMessages` buffer with no per-message
Python object. Every encoder is tested for byte equality with rosbags ``serialize_cdr``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

import numpy as np

from npts_roll.core.errors import BagError
from npts_roll.io.cdr_imu import _IMU_N_F64, _NS_PER_S, ImuBatch, join_raw

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    #: Builds ``count`` messages of one frame id from the per-message arrays.
    _BuildFn = Callable[[str, int, list[np.ndarray]], "PackedMessages"]


#: Encapsulation header of little-endian plain CDR (representation id 0x0001, no options).
CDR_LE_HEADER: Final = b"\x00\x01\x00\x00"



@dataclass(frozen=True, eq=False)
class PackedMessages:
    """N raw messages in one buffer: message i is ``data[offsets[i] : offsets[i] + lengths[i]]``.

    What the batch encoders build and :meth:`npts_roll.io.bags.BagSink.write_raw_batch` takes
    without making one Python ``bytes`` per message. ``data`` is 1-D uint8.
    """

    data: np.ndarray
    offsets: np.ndarray
    lengths: np.ndarray

    def __len__(self) -> int:
        return int(self.offsets.shape[0])

    @classmethod
    def from_rows(cls, rows: np.ndarray) -> PackedMessages:
        """One message per row of a C-contiguous (N, size) uint8 array (no copy)."""
        n, size = rows.shape
        return cls(rows.reshape(-1), np.arange(n, dtype=np.int64) * size, np.full(n, size, np.int64))

    @classmethod
    def from_list(cls, raws: Sequence[bytes | bytearray | memoryview]) -> PackedMessages:
        buf, offsets, lengths = join_raw(raws)
        return cls(np.frombuffer(buf, np.uint8), offsets, lengths)

    def part(self, start: int, stop: int) -> PackedMessages:
        """Messages ``start:stop``, sharing the buffer."""
        return PackedMessages(self.data, self.offsets[start:stop], self.lengths[start:stop])

    def to_list(self) -> list[bytes]:
        """One ``bytes`` per message."""
        n = len(self)
        if n and self.rows() is not None:
            # One bytes object per row; measured faster than slicing one big bytes object.
            return [row.tobytes() for row in self.data.reshape(n, -1)]
        data = self.data
        return [data[o : o + ln].tobytes() for o, ln in zip(self.offsets.tolist(), self.lengths.tolist(), strict=True)]

    def rows(self) -> np.ndarray | None:
        """The messages as an (N, size) view when they are equal-sized and back to back from byte 0, else None."""
        n = len(self)
        if n == 0:
            return None
        size = int(self.lengths[0])
        if self.data.shape[0] != n * size or not np.array_equal(self.offsets, np.arange(n, dtype=np.int64) * size):
            return None
        if not np.all(self.lengths == size):
            return None
        return self.data.reshape(n, size)


_EMPTY: Final = PackedMessages(np.empty(0, np.uint8), np.empty(0, np.int64), np.empty(0, np.int64))

# ---------------------------------------------------------------------------------------------
# Encoding from byte templates


class _Template:
    """Lays out one message with fixed sizes and remembers where the per-message values go.

    Offsets handed out are absolute (encapsulation header included); alignment follows CDR,
    relative to the end of the 4-byte header.
    """

    def __init__(self) -> None:
        self.data = bytearray(CDR_LE_HEADER)

    def _align(self, size: int) -> None:
        pad = (-(len(self.data) - 4)) % size
        self.data.extend(b"\x00" * pad)

    def slot(self, size: int, count: int = 1) -> int:
        """Reserve ``count`` aligned elements of ``size`` bytes; returns their offset."""
        if count:
            self._align(size)
        at = len(self.data)
        self.data.extend(b"\x00" * (size * count))
        return at

    def u32(self, value: int) -> None:
        self._align(4)
        self.data.extend(int(value).to_bytes(4, "little"))

    def string(self, text: str) -> None:
        raw = text.encode()
        if b"\x00" in raw:
            msg = f"string {text!r} contains a NUL byte, which CDR strings cannot carry"
            raise BagError(msg)
        self.u32(len(raw) + 1)
        self.data.extend(raw + b"\x00")

    def f64_sequence(self, count: int) -> int:
        self.u32(count)
        return self.slot(8, count)

    def header(self, frame_id: str) -> int:
        """std_msgs/Header: returns the offset of the stamp (int32 sec, uint32 nanosec)."""
        at = self.slot(4, 2)
        self.string(frame_id)
        return at


def _split_stamp(stamp_ns: np.ndarray) -> np.ndarray:
    """int64 ns -> (N, 2) little-endian int32 words (sec, nanosec) as builtin_interfaces/Time."""
    stamp = np.asarray(stamp_ns, dtype=np.int64).reshape(-1)
    sec, nsec = np.divmod(stamp, _NS_PER_S)
    if stamp.size and (sec.min() < -(2**31) or sec.max() >= 2**31):
        msg = "a stamp lies outside the int32 seconds of builtin_interfaces/Time (years 1901-2038)"
        raise BagError(msg)
    words = np.empty((stamp.size, 2), dtype="<i4")
    words[:, 0] = sec
    words[:, 1] = nsec.astype(np.uint32).view(np.int32)
    return words


def _fill(template: _Template, n: int, fields: list[tuple[int, np.ndarray]]) -> PackedMessages:
    """N copies of the template with per-message ``fields`` (offset, (N, k) array) written in."""
    size = len(template.data)
    out = np.empty((n, size), np.uint8)
    out[:] = np.frombuffer(bytes(template.data), np.uint8)
    for at, values in fields:
        arr = values.reshape(n, -1)
        width = arr.shape[1] * arr.dtype.itemsize
        out[:, at : at + width].view(arr.dtype)[:] = arr
    return PackedMessages.from_rows(out)


def _f64(values: np.ndarray | Sequence[Sequence[float]], n: int, width: int, name: str) -> np.ndarray:
    arr = np.asarray(values, dtype="<f8")
    if arr.ndim == 1 and width == arr.shape[0] and n == 1:
        arr = arr.reshape(1, width)
    if arr.shape != (n, width):
        msg = f"{name} must have shape ({n}, {width}), got {arr.shape}"
        raise ValueError(msg)
    return arr


def _frame_groups(frame_id: str | Sequence[str], n: int) -> list[tuple[str, np.ndarray | None]]:
    """(frame id, index of its messages or None for all) groups, so each gets one template."""
    if isinstance(frame_id, str):
        return [(frame_id, None)]
    frames = list(frame_id)
    if len(frames) != n:
        msg = f"frame_id list has {len(frames)} entries for {n} messages"
        raise ValueError(msg)
    uniq = dict.fromkeys(frames)
    if len(uniq) == 1:
        return [(frames[0], None)]
    arr = np.asarray(frames, dtype=object)
    return [(f, np.flatnonzero(arr == f)) for f in uniq]


def _encode_grouped(
    n: int,
    frame_id: str | Sequence[str],
    build: _BuildFn,
    arrays: list[np.ndarray],
) -> PackedMessages:
    groups = _frame_groups(frame_id, n)
    if len(groups) == 1:
        return build(groups[0][0], n, arrays)
    out: list[bytes] = [b""] * n
    for frame, idx in groups:
        assert idx is not None
        msgs = build(frame, int(idx.size), [a[idx] for a in arrays]).to_list()
        for i, m in zip(idx.tolist(), msgs, strict=True):
            out[i] = m
    return PackedMessages.from_list(out)


def encode_imu_batch(batch: ImuBatch) -> list[bytes]:
    """Serialize an :class:`ImuBatch` to CDR_LE ``sensor_msgs/msg/Imu``, one ``bytes`` each.

    Byte-identical to rosbags ``serialize_cdr`` (little endian) of the same messages.
    """
    return pack_imu(batch).to_list()


def pack_imu(batch: ImuBatch) -> PackedMessages:
    """:func:`encode_imu_batch` into one buffer."""
    n = len(batch)
    arrays = [
        _split_stamp(batch.stamp_ns),
        _f64(batch.orientation, n, 4, "orientation"),
        _f64(batch.orientation_cov, n, 9, "orientation_cov"),
        _f64(batch.angular_velocity, n, 3, "angular_velocity"),
        _f64(batch.angular_velocity_cov, n, 9, "angular_velocity_cov"),
        _f64(batch.linear_acceleration, n, 3, "linear_acceleration"),
        _f64(batch.linear_acceleration_cov, n, 9, "linear_acceleration_cov"),
    ]

    def build(frame: str, count: int, parts: list[np.ndarray]) -> PackedMessages:
        t = _Template()
        stamp_at = t.header(frame)
        at = t.slot(8, _IMU_N_F64)
        fields = [(stamp_at, parts[0])]
        for part in parts[1:]:
            fields.append((at, part))
            at += 8 * part.shape[1]
        return _fill(t, count, fields)

    if n == 0:
        return _EMPTY
    return _encode_grouped(n, batch.frame_id, build, arrays)


def _accel_stamped_layout(frame: str) -> tuple[_Template, int, int]:
    """AccelStamped: the template, the stamp offset and the offset of linear xyz + angular xyz."""
    t = _Template()
    stamp_at = t.header(frame)
    return t, stamp_at, t.slot(8, 6)


def encode_accel_stamped_batch(
    stamp_ns: np.ndarray,
    frame_id: str | Sequence[str],
    linear: np.ndarray,
    angular: np.ndarray,
) -> list[bytes]:
    """CDR_LE ``geometry_msgs/msg/AccelStamped``: ``linear`` (N, 3) m/s^2, ``angular`` (N, 3) rad/s^2."""
    return pack_accel_stamped(stamp_ns, frame_id, linear, angular).to_list()


def pack_accel_stamped(
    stamp_ns: np.ndarray,
    frame_id: str | Sequence[str],
    linear: np.ndarray,
    angular: np.ndarray,
) -> PackedMessages:
    """:func:`encode_accel_stamped_batch` into one buffer."""
    stamps = _split_stamp(stamp_ns)
    n = stamps.shape[0]
    arrays = [stamps, _f64(linear, n, 3, "linear"), _f64(angular, n, 3, "angular")]

    def build(frame: str, count: int, parts: list[np.ndarray]) -> PackedMessages:
        t, stamp_at, at = _accel_stamped_layout(frame)
        return _fill(t, count, [(stamp_at, parts[0]), (at, parts[1]), (at + 24, parts[2])])

    if n == 0:
        return _EMPTY
    return _encode_grouped(n, frame_id, build, arrays)


def _joint_state_layout(frame: str, names: Sequence[str], *, with_effort: bool) -> tuple[_Template, int, list[int]]:
    """JointState: the template, the stamp offset and the offsets of position, velocity (, effort)."""
    t = _Template()
    stamp_at = t.header(frame)
    n_joints = len(names)
    t.u32(n_joints)
    for name in names:
        t.string(name)
    seq_at = [t.f64_sequence(n_joints), t.f64_sequence(n_joints)]
    if with_effort:
        seq_at.append(t.f64_sequence(n_joints))
    else:
        t.u32(0)
    return t, stamp_at, seq_at


def encode_joint_state_batch(
    stamp_ns: np.ndarray,
    frame_id: str | Sequence[str],
    names: Sequence[str],
    position: np.ndarray,
    velocity: np.ndarray,
    effort: np.ndarray | None = None,
) -> list[bytes]:
    """CDR_LE ``sensor_msgs/msg/JointState`` with the same joint ``names`` in every message.

    ``position`` and ``velocity`` are (N, len(names)) in the joints' units (m or rad, m/s or
    rad/s); ``effort`` likewise or ``None`` for an empty effort sequence.
    """
    return pack_joint_state(stamp_ns, frame_id, names, position, velocity, effort).to_list()


def pack_joint_state(
    stamp_ns: np.ndarray,
    frame_id: str | Sequence[str],
    names: Sequence[str],
    position: np.ndarray,
    velocity: np.ndarray,
    effort: np.ndarray | None = None,
) -> PackedMessages:
    """:func:`encode_joint_state_batch` into one buffer."""
    stamps = _split_stamp(stamp_ns)
    n = stamps.shape[0]
    n_joints = len(names)
    arrays = [
        stamps,
        _f64(position, n, n_joints, "position"),
        _f64(velocity, n, n_joints, "velocity"),
    ]
    if effort is not None:
        arrays.append(_f64(effort, n, n_joints, "effort"))

    def build(frame: str, count: int, parts: list[np.ndarray]) -> PackedMessages:
        t, stamp_at, seq_at = _joint_state_layout(frame, names, with_effort=effort is not None)
        fields = [(stamp_at, parts[0]), *zip(seq_at, parts[1:], strict=True)]
        return _fill(t, count, [f for f in fields if f[1].size])

    if n == 0:
        return _EMPTY
    return _encode_grouped(n, frame_id, build, arrays)


def encode_float64_multiarray(
    data: np.ndarray,
    *,
    dims: Sequence[tuple[str, int, int]] = (),
    data_offset: int = 0,
) -> list[bytes]:
    """CDR_LE ``std_msgs/msg/Float64MultiArray``, one message per row of ``data`` (N, k).

    ``dims`` is the layout's ``(label, size, stride)`` list, the same for every message.
    """
    arr = np.asarray(data, dtype="<f8")
    if arr.ndim == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2:
        msg = f"data must be (N, k), got shape {arr.shape}"
        raise ValueError(msg)
    n, k = arr.shape
    t = _Template()
    t.u32(len(dims))
    for label, size, stride in dims:
        t.string(label)
        t.u32(size)
        t.u32(stride)
    t.u32(data_offset)
    at = t.f64_sequence(k)
    if n == 0:
        return []
    return _fill(t, n, [(at, arr)] if k else []).to_list()




class StampedTemplate:
    """One message layout with a fixed frame id; per message only the stamp and float64 runs change.

    Not thread-safe: each publishing thread keeps its own.
    """

    _STAMP: Final = struct.Struct("<iI")

    def __init__(self, template: _Template, stamp_at: int, runs: Sequence[tuple[int, int]]) -> None:
        self._buf = bytearray(template.data)
        self._stamp_at = stamp_at
        self._runs = [(at, struct.Struct(f"<{count}d")) for at, count in runs]

    def encode(self, stamp_ns: int, *runs: Sequence[float]) -> bytes:
        """The message with ``stamp_ns`` and one sequence of floats per run, in layout order."""
        buf = self._buf
        self._STAMP.pack_into(buf, self._stamp_at, *divmod(stamp_ns, _NS_PER_S))
        for (at, packer), values in zip(self._runs, runs, strict=True):
            packer.pack_into(buf, at, *values)
        return bytes(buf)


def accel_stamped_template(frame_id: str) -> StampedTemplate:
    """``geometry_msgs/msg/AccelStamped``; ``encode(stamp_ns, (lx, ly, lz, ax, ay, az))``."""
    t, stamp_at, at = _accel_stamped_layout(frame_id)
    return StampedTemplate(t, stamp_at, [(at, 6)])


def joint_state_template(frame_id: str, names: Sequence[str]) -> StampedTemplate:
    """``sensor_msgs/msg/JointState`` without effort; ``encode(stamp_ns, position, velocity)``."""
    t, stamp_at, (pos_at, vel_at) = _joint_state_layout(frame_id, names, with_effort=False)
    return StampedTemplate(t, stamp_at, [(pos_at, len(names)), (vel_at, len(names))])
