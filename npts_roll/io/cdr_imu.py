"""Decoding ``sensor_msgs/msg/Imu`` from raw CDR: in bulk into arrays, and one message at a time.

:func:`decode_imu_buffer` decodes N messages in one compiled loop (the offline replay and
:func:`npts_roll.io.bags.read_imu`); :func:`decode_imu_message` decodes one (the live node).
Both accept and refuse exactly the same messages, with one status code (:class:`ImuStatus`) and
one reason text per code. The wire format is described in :mod:`npts_roll.io.cdr`.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import TYPE_CHECKING, Final, NamedTuple

import numpy as np
from numba import njit

from npts_roll.core.errors import BagError

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence



IMU_MSGTYPE: Final = "sensor_msgs/msg/Imu"

#: float64 values that follow the Imu header: orientation 4, then 9 + 3 + 9 + 3 + 9.
_IMU_N_F64: Final = 37
_NS_PER_S: Final = 1_000_000_000
#: The largest stamp an answer can carry: int32 seconds, nanoseconds below 1e9.
_MAX_STAMP_NS: Final = (2**31 - 1) * _NS_PER_S + _NS_PER_S - 1


class ImuStatus(IntEnum):
    """What both Imu decoders made of one message: OK, or why it was refused.

    The bulk decoder (:func:`decode_imu_buffer`) and the one-message decoder
    (:func:`decode_imu_message`) return these codes' :attr:`reason` texts, so a report reads
    the same whichever path counted the message.
    """

    OK = 0
    SHORT = 1
    BIG_ENDIAN = 2
    BAD_ENCAPSULATION = 3
    ZERO_FRAME_LENGTH = 4
    FRAME_OVERRUN = 5
    FRAME_UNTERMINATED = 6
    TRUNCATED = 7
    TOO_LONG = 8
    FRAME_NOT_UTF8 = 9
    STAMP_OVERFLOW = 10

    @property
    def reason(self) -> str:
        """The one-line reason a user reads in a report (empty for OK)."""
        return IMU_STATUS_REASONS[self]


#: The reason text of every status, in one place; what a user reads in ``rejected`` and reports.
IMU_STATUS_REASONS: Final[Mapping[ImuStatus, str]] = {
    ImuStatus.OK: "",
    ImuStatus.SHORT: "shorter than the 4-byte CDR header plus the 12 bytes of stamp and frame_id length",
    ImuStatus.BIG_ENDIAN: "big-endian CDR (encapsulation 0x0000); only little-endian CDR_LE (0x0001) is supported",
    ImuStatus.BAD_ENCAPSULATION: "unknown CDR encapsulation (expected 00 01 for CDR_LE)",
    ImuStatus.ZERO_FRAME_LENGTH: "frame_id length field is 0 (a CDR string always counts its NUL terminator)",
    ImuStatus.FRAME_OVERRUN: "frame_id runs past the end of the message",
    ImuStatus.FRAME_UNTERMINATED: "frame_id lacks its NUL terminator",
    ImuStatus.TRUNCATED: "message is shorter than an Imu with this frame_id (truncated)",
    ImuStatus.TOO_LONG: "message is longer than an Imu with this frame_id (wrong type or corrupt)",
    ImuStatus.FRAME_NOT_UTF8: "frame_id is not valid UTF-8",
    ImuStatus.STAMP_OVERFLOW: "stamp nanosec of 1e9 or more carries past the int32 seconds of builtin_interfaces/Time",
}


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
    frame_id, and an :class:`ImuStatus` code. Returns whether every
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
            status[i] = ImuStatus.SHORT
            continue
        if buf[o] != 0:
            status[i] = ImuStatus.BAD_ENCAPSULATION
            continue
        if buf[o + 1] == 0:
            status[i] = ImuStatus.BIG_ENDIAN
            continue
        if buf[o + 1] != 1:
            status[i] = ImuStatus.BAD_ENCAPSULATION
            continue
        # Origin of CDR alignment: the byte after the encapsulation header.
        b = o + 4
        body = ln - 4
        slen = np.int64(buf[b + 8]) | (np.int64(buf[b + 9]) << 8) | (np.int64(buf[b + 10]) << 16) | (np.int64(buf[b + 11]) << 24)
        if slen == 0:
            status[i] = ImuStatus.ZERO_FRAME_LENGTH
            continue
        if 12 + slen > body:
            status[i] = ImuStatus.FRAME_OVERRUN
            continue
        if buf[b + 12 + slen - 1] != 0:
            status[i] = ImuStatus.FRAME_UNTERMINATED
            continue
        q = (12 + slen + 7) & ~7
        if body < q + 296:
            status[i] = ImuStatus.TRUNCATED
            continue
        if body > q + 296 + 3:
            status[i] = ImuStatus.TOO_LONG
            continue
        status[i] = ImuStatus.OK
        sec = np.int64(buf[b]) | (np.int64(buf[b + 1]) << 8) | (np.int64(buf[b + 2]) << 16) | (np.int64(buf[b + 3]) << 24)
        if sec >= 2**31:
            sec -= 2**32
        nsec = np.int64(buf[b + 4]) | (np.int64(buf[b + 5]) << 8) | (np.int64(buf[b + 6]) << 16) | (np.int64(buf[b + 7]) << 24)
        stamp_ns[i] = sec * 1_000_000_000 + nsec
        if stamp_ns[i] > _MAX_STAMP_NS:
            status[i] = ImuStatus.STAMP_OVERFLOW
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

    ok = status == ImuStatus.OK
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
                status[ok] = ImuStatus.FRAME_NOT_UTF8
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
                status[i] = ImuStatus.FRAME_NOT_UTF8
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
        rejected_reason=[IMU_STATUS_REASONS[ImuStatus(int(status[i]))] for i in bad.tolist()],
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
        return ImuStatus.SHORT.reason
    if raw[0] != 0 or raw[1] not in (0, 1):
        return ImuStatus.BAD_ENCAPSULATION.reason
    if raw[1] == 0:
        return ImuStatus.BIG_ENDIAN.reason
    sec, nsec, slen = _HEAD_LE.unpack_from(raw, 4)
    body = ln - 4
    if slen == 0:
        return ImuStatus.ZERO_FRAME_LENGTH.reason
    if 12 + slen > body:
        return ImuStatus.FRAME_OVERRUN.reason
    if raw[4 + 12 + slen - 1] != 0:
        return ImuStatus.FRAME_UNTERMINATED.reason
    q = (12 + slen + 7) & ~7
    if body < q + 8 * _IMU_N_F64:
        return ImuStatus.TRUNCATED.reason
    if body > q + 8 * _IMU_N_F64 + 3:
        return ImuStatus.TOO_LONG.reason
    stamp_ns = sec * _NS_PER_S + nsec
    if stamp_ns > _MAX_STAMP_NS:
        return ImuStatus.STAMP_OVERFLOW.reason
    try:
        frame = bytes(raw[16 : 16 + slen - 1]).decode()
    except UnicodeDecodeError:
        return ImuStatus.FRAME_NOT_UTF8.reason
    v = _IMU_USED_LE.unpack_from(raw, 4 + q)
    return ImuSample(stamp_ns, frame, v[0:4], v[4], v[5:8], v[8:11])

