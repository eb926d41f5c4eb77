"""Fast CDR codecs for the messages the offline replay reads and writes in bulk.

rosbags' generated Python (de)serializers cost about 9 us per ``sensor_msgs/msg/Imu``; a 278 s,
1 kHz recording replayed at 300x real time leaves about 3 us per message for everything. The
codecs here do the per-message work in one compiled loop (decode) or with whole-array numpy
operations on a byte template (encode), so a message costs a fraction of a microsecond.

Wire format (OMG XCDR1 plain CDR, as rmw_fastrtps writes it): a 4-byte encapsulation header
(``00 01`` little endian, ``00 00`` big endian, two option bytes), then the fields, each aligned
to its own size *relative to the end of that header*. A string is a ``uint32`` byte count that
includes the terminating NUL, then the bytes. A sequence is a ``uint32`` element count, then the
elements; the elements are aligned only when there is at least one. rosbags tolerates up to three
bytes of trailing padding and so do we.

Every encoder is tested for byte equality with ``Typestore.serialize_cdr`` and the decoder for
equality with ``Typestore.deserialize_cdr`` (``test/test_cdr.py``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Final, NamedTuple

import numpy as np
from numba import njit

from npts_roll.core.errors import BagError

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from rosbags.typesys.store import Typestore

    #: Builds ``count`` messages of one frame id from the per-message arrays.
    _BuildFn = Callable[[str, int, list[np.ndarray]], list[bytes]]

IMU_MSGTYPE: Final = "sensor_msgs/msg/Imu"
ACCEL_STAMPED_MSGTYPE: Final = "geometry_msgs/msg/AccelStamped"
JOINT_STATE_MSGTYPE: Final = "sensor_msgs/msg/JointState"
FLOAT64_MULTIARRAY_MSGTYPE: Final = "std_msgs/msg/Float64MultiArray"

#: Encapsulation header of little-endian plain CDR (representation id 0x0001, no options).
CDR_LE_HEADER: Final = b"\x00\x01\x00\x00"

#: float64 values that follow the Imu header: orientation 4, then 9 + 3 + 9 + 3 + 9.
_IMU_N_F64: Final = 37
_NS_PER_S: Final = 1_000_000_000

# Per-message status of the decode kernel; the reasons are what a user reads in a report.
_OK: Final = 0
_REASONS: Final = {
    1: "shorter than the 4-byte CDR header plus the 12 bytes of stamp and frame_id length",
    2: "big-endian CDR (encapsulation 0x0000); only little-endian CDR_LE (0x0001) is supported",
    3: "unknown CDR encapsulation (expected 00 01 for CDR_LE)",
    4: "frame_id length field is 0 (a CDR string always counts its NUL terminator)",
    5: "frame_id runs past the end of the message",
    6: "frame_id lacks its NUL terminator",
    7: "message is shorter than an Imu with this frame_id (truncated)",
    8: "message is longer than an Imu with this frame_id (wrong type or corrupt)",
    9: "frame_id is not valid UTF-8",
    10: "stamp nanosec of 1e9 or more carries past the int32 seconds of builtin_interfaces/Time",
}
_STATUS_BAD_UTF8: Final = 9
#: The largest stamp an answer can carry: int32 seconds, nanoseconds below 1e9.
_MAX_STAMP_NS: Final = (2**31 - 1) * _NS_PER_S + _NS_PER_S - 1


@lru_cache(maxsize=1)
def jazzy_typestore() -> Typestore:
    """The rosbags type store for ROS 2 Jazzy, built once (it takes tens of milliseconds)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@dataclass(frozen=True, eq=False)
class ImuBatch:
    """N ``sensor_msgs/msg/Imu`` messages as arrays, in message order.

    Units are those of the message definition (REP-103/REP-145): ``orientation`` is a unit
    quaternion ``(x, y, z, w)``; ``angular_velocity`` is rad/s; ``linear_acceleration`` is m/s^2;
    each ``*_cov`` is the row-major 3x3 covariance flattened to 9 (element 0 = -1 means "not
    provided", per the message comment). ``stamp_ns`` is ``header.stamp`` as integer ns.

    ``frame_id`` is the common ``header.frame_id`` when every message carries the same one (the
    usual case, and ``""`` for an empty batch), otherwise the list of per-message frame ids.
    """

    stamp_ns: np.ndarray
    orientation: np.ndarray
    orientation_cov: np.ndarray
    angular_velocity: np.ndarray
    angular_velocity_cov: np.ndarray
    linear_acceleration: np.ndarray
    linear_acceleration_cov: np.ndarray
    frame_id: str | list[str]

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])

    def frame_ids(self) -> list[str]:
        """One frame id per message, whichever form ``frame_id`` has."""
        if isinstance(self.frame_id, str):
            return [self.frame_id] * len(self)
        return list(self.frame_id)

    def select(self, index: np.ndarray) -> ImuBatch:
        """A new batch with the messages picked by an index array or boolean mask."""
        frames: str | list[str]
        if isinstance(self.frame_id, str):
            frames = self.frame_id
        else:
            picked = [self.frame_id[i] for i in np.arange(len(self))[index]]
            frames = _common_or_list(picked)
        return ImuBatch(
            stamp_ns=self.stamp_ns[index],
            orientation=self.orientation[index],
            orientation_cov=self.orientation_cov[index],
            angular_velocity=self.angular_velocity[index],
            angular_velocity_cov=self.angular_velocity_cov[index],
            linear_acceleration=self.linear_acceleration[index],
            linear_acceleration_cov=self.linear_acceleration_cov[index],
            frame_id=frames,
        )

    @staticmethod
    def empty() -> ImuBatch:
        """A batch of zero messages with the right shapes and dtypes."""
        return _imu_batch(np.empty(0, np.int64), _empty_imu_arrays(0), "")


@dataclass(frozen=True, eq=False)
class ImuDecodeResult:
    """What :func:`decode_imu_buffer` made of N raw messages: the good ones and why the rest failed.

    ``batch`` holds the accepted messages in input order; ``accepted_index`` says which input
    message each row came from. ``rejected_index[i]`` failed for ``rejected_reason[i]``.
    """

    batch: ImuBatch
    accepted_index: np.ndarray
    rejected_index: np.ndarray
    rejected_reason: list[str]

    @property
    def n_input(self) -> int:
        return len(self.batch) + int(self.rejected_index.shape[0])


def _common_or_list(frames: list[str]) -> str | list[str]:
    if not frames:
        return ""
    first = frames[0]
    return first if all(f == first for f in frames) else frames


def _empty_imu_arrays(n: int) -> list[np.ndarray]:
    """Fresh output arrays in ``ImuBatch`` field order after ``stamp_ns``."""
    return [np.empty((n, w), np.float64) for w in _IMU_WIDTHS]


#: Widths of the float64 fields of Imu in wire order: orientation, its covariance, angular
#: velocity, its covariance, linear acceleration, its covariance.
_IMU_WIDTHS: Final = (4, 9, 3, 9, 3, 9)


def _imu_batch(stamp_ns: np.ndarray, parts: list[np.ndarray], frame_id: str | list[str]) -> ImuBatch:
    return ImuBatch(
        stamp_ns,
        parts[0],
        parts[1],
        parts[2],
        parts[3],
        parts[4],
        parts[5],
        frame_id,
    )


# ---------------------------------------------------------------------------------------------
# Decoding


@njit(cache=True, nogil=True)
def _imu_kernel(
    buf: np.ndarray,
    offsets: np.ndarray,
    lengths: np.ndarray,
    stamp_ns: np.ndarray,
    o0: np.ndarray,
    o1: np.ndarray,
    o2: np.ndarray,
    o3: np.ndarray,
    o4: np.ndarray,
    o5: np.ndarray,
    frame_off: np.ndarray,
    frame_len: np.ndarray,
    status: np.ndarray,
) -> bool:
    """Decode N Imu messages found in ``buf`` (uint8) at ``offsets`` with ``lengths``.

    Writes row i of the six float64 fields through their uint8 views ``o0..o5`` (N x 8*width),
    ``stamp_ns[i] = sec * 1e9 + nanosec``, the absolute position and length (without NUL) of the
    frame_id, and a status code (0 = ok, else a key of ``_REASONS``). Returns whether every
    accepted message has the same frame_id bytes as the first accepted one.
    """
    n = offsets.shape[0]
    same_frame = True
    ref_off = np.int64(-1)
    ref_len = np.int64(-1)
    for i in range(n):
        o = offsets[i]
        ln = lengths[i]
        frame_off[i] = 0
        frame_len[i] = 0
        if ln < 16:
            status[i] = 1
            continue
        if buf[o] != 0:
            status[i] = 3
            continue
        if buf[o + 1] == 0:
            status[i] = 2
            continue
        if buf[o + 1] != 1:
            status[i] = 3
            continue
        # Origin of CDR alignment: the byte after the encapsulation header.
        b = o + 4
        body = ln - 4
        slen = np.int64(buf[b + 8]) | (np.int64(buf[b + 9]) << 8) | (np.int64(buf[b + 10]) << 16) | (np.int64(buf[b + 11]) << 24)
        if slen == 0:
            status[i] = 4
            continue
        if 12 + slen > body:
            status[i] = 5
            continue
        if buf[b + 12 + slen - 1] != 0:
            status[i] = 6
            continue
        q = (12 + slen + 7) & ~7
        if body < q + 296:
            status[i] = 7
            continue
        if body > q + 296 + 3:
            status[i] = 8
            continue
        status[i] = 0
        sec = np.int64(buf[b]) | (np.int64(buf[b + 1]) << 8) | (np.int64(buf[b + 2]) << 16) | (np.int64(buf[b + 3]) << 24)
        if sec >= 2**31:
            sec -= 2**32
        nsec = np.int64(buf[b + 4]) | (np.int64(buf[b + 5]) << 8) | (np.int64(buf[b + 6]) << 16) | (np.int64(buf[b + 7]) << 24)
        stamp_ns[i] = sec * 1_000_000_000 + nsec
        if stamp_ns[i] > _MAX_STAMP_NS:
            status[i] = 10
            continue
        q += b
        o0[i, :] = buf[q : q + 32]
        q += 32
        o1[i, :] = buf[q : q + 72]
        q += 72
        o2[i, :] = buf[q : q + 24]
        q += 24
        o3[i, :] = buf[q : q + 72]
        q += 72
        o4[i, :] = buf[q : q + 24]
        q += 24
        o5[i, :] = buf[q : q + 72]
        fo = b + 12
        fl = slen - 1
        frame_off[i] = fo
        frame_len[i] = fl
        if ref_off < 0:
            ref_off = fo
            ref_len = fl
        elif same_frame:
            if fl != ref_len:
                same_frame = False
            else:
                for k in range(fl):
                    if buf[fo + k] != buf[ref_off + k]:
                        same_frame = False
                        break
    return same_frame


def _as_u8(buf: bytes | bytearray | memoryview | np.ndarray) -> np.ndarray:
    if isinstance(buf, np.ndarray):
        if buf.dtype != np.uint8 or buf.ndim != 1:
            msg = f"buffer must be a 1-D uint8 array, got {buf.dtype} with shape {buf.shape}"
            raise TypeError(msg)
        return np.ascontiguousarray(buf)
    return np.frombuffer(buf, dtype=np.uint8)


def decode_imu_buffer(
    buf: bytes | bytearray | memoryview | np.ndarray,
    offsets: np.ndarray,
    lengths: np.ndarray,
) -> ImuDecodeResult:
    """Decode Imu messages stored anywhere in one buffer; never raises for a bad message.

    ``offsets[i]`` and ``lengths[i]`` locate message i (encapsulation header included) in
    ``buf``. Messages that are not a well-formed little-endian Imu are reported in the result,
    not raised, so a reader can count them as rejected. Raises ``ValueError`` only when the
    offsets point outside the buffer (a programming error, not a data error).
    """
    u8 = _as_u8(buf)
    off = np.ascontiguousarray(offsets, dtype=np.int64)
    lens = np.ascontiguousarray(lengths, dtype=np.int64)
    n = int(off.shape[0])
    if lens.shape != off.shape or off.ndim != 1:
        msg = f"offsets and lengths must be 1-D and equal in shape, got {off.shape} and {lens.shape}"
        raise ValueError(msg)
    if n and (int(off.min()) < 0 or int(lens.min()) < 0 or int((off + lens).max()) > u8.shape[0]):
        msg = "offsets/lengths point outside the buffer"
        raise ValueError(msg)

    stamp_ns = np.empty(n, np.int64)
    parts = _empty_imu_arrays(n)
    frame_off = np.empty(n, np.int64)
    frame_len = np.empty(n, np.int64)
    status = np.empty(n, np.int8)
    same_frame = True
    if n:
        v = [p.view(np.uint8) for p in parts]  # the kernel copies bytes: no alignment needed
        same_frame = bool(
            _imu_kernel(
                u8,
                off,
                lens,
                stamp_ns,
                v[0],
                v[1],
                v[2],
                v[3],
                v[4],
                v[5],
                frame_off,
                frame_len,
                status,
            )
        )

    ok = status == _OK
    # Frame ids: decode each distinct byte string once (usually there is exactly one).
    frames: str | list[str]
    if same_frame:
        frames = ""
        first = np.flatnonzero(ok)
        if first.size:
            i0 = int(first[0])
            raw_frame = u8[frame_off[i0] : frame_off[i0] + frame_len[i0]].tobytes()
            try:
                frames = raw_frame.decode()
            except UnicodeDecodeError:
                status[ok] = _STATUS_BAD_UTF8
                ok[:] = False
    else:
        cache: dict[bytes, str | None] = {}
        per_msg: list[str] = []
        for i in np.flatnonzero(ok).tolist():
            key = u8[frame_off[i] : frame_off[i] + frame_len[i]].tobytes()
            if key not in cache:
                try:
                    cache[key] = key.decode()
                except UnicodeDecodeError:
                    cache[key] = None
            text = cache[key]
            if text is None:
                status[i] = _STATUS_BAD_UTF8
                ok[i] = False
            else:
                per_msg.append(text)
        frames = _common_or_list(per_msg)

    if not ok.all():
        stamp_ns = stamp_ns[ok]
        parts = [p[ok] for p in parts]
    bad = np.flatnonzero(~ok)
    return ImuDecodeResult(
        batch=_imu_batch(stamp_ns, parts, frames),
        accepted_index=np.flatnonzero(ok),
        rejected_index=bad,
        rejected_reason=[_REASONS[int(status[i])] for i in bad.tolist()],
    )


def join_raw(raws: Sequence[bytes | bytearray | memoryview]) -> tuple[bytes, np.ndarray, np.ndarray]:
    """Concatenate raw messages into one buffer; returns ``(buffer, offsets, lengths)``."""
    n = len(raws)
    lengths = np.fromiter(map(len, raws), dtype=np.int64, count=n)
    offsets = np.zeros(n, np.int64)
    if n > 1:
        np.cumsum(lengths[:-1], out=offsets[1:])
    return b"".join(raws), offsets, lengths


def decode_imu_batch(raws: Sequence[bytes | bytearray | memoryview]) -> ImuBatch:
    """Decode raw little-endian CDR ``sensor_msgs/msg/Imu`` messages into arrays.

    Raises :class:`BagError` naming the first message (by index in ``raws``) that is big endian,
    short, truncated or otherwise not an Imu. Use :func:`decode_imu_buffer` to keep the good
    messages and count the bad ones instead.
    """
    buf, offsets, lengths = join_raw(raws)
    result = decode_imu_buffer(buf, offsets, lengths)
    if result.rejected_index.size:
        idx = int(result.rejected_index[0])
        more = result.rejected_index.size - 1
        tail = f" ({more} more bad messages follow)" if more else ""
        msg = (
            f"Imu message {idx} cannot be decoded: {result.rejected_reason[0]}{tail}; check that "
            f"the topic really carries {IMU_MSGTYPE} recorded as CDR"
        )
        raise BagError(msg)
    return result.batch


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


def _fill(template: _Template, n: int, fields: list[tuple[int, np.ndarray]]) -> list[bytes]:
    """N copies of the template with per-message ``fields`` (offset, (N, k) array) written in."""
    size = len(template.data)
    out = np.empty((n, size), np.uint8)
    out[:] = np.frombuffer(bytes(template.data), np.uint8)
    for at, values in fields:
        arr = values.reshape(n, -1)
        width = arr.shape[1] * arr.dtype.itemsize
        out[:, at : at + width].view(arr.dtype)[:] = arr
    # One bytes object per row; measured faster than slicing one big bytes object.
    return [row.tobytes() for row in out]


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
) -> list[bytes]:
    out: list[bytes] = [b""] * n
    for frame, idx in _frame_groups(frame_id, n):
        picked = arrays if idx is None else [a[idx] for a in arrays]
        count = n if idx is None else int(idx.size)
        msgs = build(frame, count, picked)
        if idx is None:
            return msgs
        for i, m in zip(idx.tolist(), msgs, strict=True):
            out[i] = m
    return out


def encode_imu_batch(batch: ImuBatch) -> list[bytes]:
    """Serialize an :class:`ImuBatch` to CDR_LE ``sensor_msgs/msg/Imu``, one ``bytes`` each.

    Byte-identical to rosbags ``serialize_cdr`` (little endian) of the same messages.
    """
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

    def build(frame: str, count: int, parts: list[np.ndarray]) -> list[bytes]:
        t = _Template()
        stamp_at = t.header(frame)
        at = t.slot(8, _IMU_N_F64)
        fields = [(stamp_at, parts[0])]
        for part in parts[1:]:
            fields.append((at, part))
            at += 8 * part.shape[1]
        return _fill(t, count, fields)

    if n == 0:
        return []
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
    stamps = _split_stamp(stamp_ns)
    n = stamps.shape[0]
    arrays = [stamps, _f64(linear, n, 3, "linear"), _f64(angular, n, 3, "angular")]

    def build(frame: str, count: int, parts: list[np.ndarray]) -> list[bytes]:
        t, stamp_at, at = _accel_stamped_layout(frame)
        return _fill(t, count, [(stamp_at, parts[0]), (at, parts[1]), (at + 24, parts[2])])

    if n == 0:
        return []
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

    def build(frame: str, count: int, parts: list[np.ndarray]) -> list[bytes]:
        t, stamp_at, seq_at = _joint_state_layout(frame, names, with_effort=effort is not None)
        fields = [(stamp_at, parts[0]), *zip(seq_at, parts[1:], strict=True)]
        return _fill(t, count, [f for f in fields if f[1].size])

    if n == 0:
        return []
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
    return _fill(t, n, [(at, arr)] if k else [])


def encode_message(message: object, msgtype: str) -> bytes:
    """Serialize any Jazzy message object through rosbags (for low-rate topics)."""
    return bytes(jazzy_typestore().serialize_cdr(message, msgtype, little_endian=True))


def decode_message(raw: bytes | memoryview, msgtype: str) -> object:
    """Deserialize any Jazzy message through rosbags; raises :class:`BagError` on bad data."""
    from rosbags.serde import SerdeError

    try:
        return jazzy_typestore().deserialize_cdr(raw, msgtype)
    except (SerdeError, KeyError) as err:
        msg = f"cannot decode a {msgtype} message: {err}"
        raise BagError(msg) from err


# ---------------------------------------------------------------------------------------------
# One message at a time, for the live node
#
# The node takes each Imu as raw CDR and publishes its answers as raw CDR: rclpy's conversion of
# a message to and from its Python object costs tens of microseconds, these a microsecond or two.


class ImuSample(NamedTuple):
    """One ``sensor_msgs/msg/Imu``, units as in :class:`ImuBatch` (the covariances but one left out)."""

    stamp_ns: int
    frame_id: str
    orientation: tuple[float, float, float, float]  # x, y, z, w
    #: orientation_covariance[0]; -1 means the IMU gives no orientation (message comment).
    orientation_cov0: float
    angular_velocity: tuple[float, float, float]  # rad/s
    linear_acceleration: tuple[float, float, float]  # m/s^2


_HEAD_LE: Final = struct.Struct("<iII")  # stamp sec, stamp nanosec, frame_id byte count
# The 37 float64 after the header, only those the node uses: orientation (4) and its covariance's
# first element, angular velocity (3, after 8 more covariance values) and linear acceleration (3).
_IMU_USED_LE: Final = struct.Struct("<5d64x3d72x3d72x")


def decode_imu_message(raw: bytes | bytearray | memoryview) -> ImuSample | str:
    """Decode one raw CDR Imu; a bad message gives the reason as a string, never an exception.

    Accepts and refuses exactly what :func:`decode_imu_buffer` does, with the same reasons.
    """
    ln = len(raw)
    if ln < 16:
        return _REASONS[1]
    if raw[0] != 0 or raw[1] not in (0, 1):
        return _REASONS[3]
    if raw[1] == 0:
        return _REASONS[2]
    sec, nsec, slen = _HEAD_LE.unpack_from(raw, 4)
    body = ln - 4
    if slen == 0:
        return _REASONS[4]
    if 12 + slen > body:
        return _REASONS[5]
    if raw[4 + 12 + slen - 1] != 0:
        return _REASONS[6]
    q = (12 + slen + 7) & ~7
    if body < q + 8 * _IMU_N_F64:
        return _REASONS[7]
    if body > q + 8 * _IMU_N_F64 + 3:
        return _REASONS[8]
    stamp_ns = sec * _NS_PER_S + nsec
    if stamp_ns > _MAX_STAMP_NS:
        return _REASONS[10]
    try:
        frame = bytes(raw[16 : 16 + slen - 1]).decode()
    except UnicodeDecodeError:
        return _REASONS[_STATUS_BAD_UTF8]
    v = _IMU_USED_LE.unpack_from(raw, 4 + q)
    return ImuSample(stamp_ns, frame, v[0:4], v[4], v[5:8], v[8:11])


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
