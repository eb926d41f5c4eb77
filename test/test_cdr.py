"""The fast CDR codecs agree exactly with rosbags' own serializer and deserializer."""

from __future__ import annotations

import dataclasses
import struct
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from npts_roll.core.errors import BagError
from npts_roll.io import cdr
from npts_roll.io.cdr import ImuBatch

if TYPE_CHECKING:
    from collections.abc import Callable

    from rosbags.typesys.store import Typestore

IMU = "sensor_msgs/msg/Imu"
#: Frame id lengths around every 4- and 8-byte alignment boundary of the following float64s.
FRAME_LENGTHS = (0, 1, 3, 4, 7, 8, 13)


def _store() -> Typestore:
    return cdr.jazzy_typestore()


def _header(stamp_ns: int, frame: str) -> Any:
    t = _store().types
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return t["std_msgs/msg/Header"](t["builtin_interfaces/msg/Time"](sec, nsec), frame)


def _random_imu_batch(n: int, rng: np.random.Generator, frame: str | list[str]) -> ImuBatch:
    return ImuBatch(
        # Negative seconds too: builtin_interfaces/Time.sec is a signed int32.
        stamp_ns=rng.integers(-(2**31) * 10**9, (2**31 - 1) * 10**9, size=n),
        orientation=rng.normal(size=(n, 4)),
        orientation_cov=rng.normal(size=(n, 9)),
        angular_velocity=rng.normal(size=(n, 3)),
        angular_velocity_cov=rng.normal(size=(n, 9)),
        linear_acceleration=rng.normal(size=(n, 3)) * 10.0,
        linear_acceleration_cov=rng.normal(size=(n, 9)),
        frame_id=frame,
    )


def _rosbags_imu(batch: ImuBatch, i: int) -> object:
    t = _store().types
    v3 = t["geometry_msgs/msg/Vector3"]
    return t[IMU](
        _header(int(batch.stamp_ns[i]), batch.frame_ids()[i]),
        t["geometry_msgs/msg/Quaternion"](*batch.orientation[i]),
        batch.orientation_cov[i].copy(),
        v3(*batch.angular_velocity[i]),
        batch.angular_velocity_cov[i].copy(),
        v3(*batch.linear_acceleration[i]),
        batch.linear_acceleration_cov[i].copy(),
    )


def _serialize(msg: object, msgtype: str, *, little_endian: bool = True) -> bytes:
    return bytes(_store().serialize_cdr(msg, msgtype, little_endian=little_endian))


def _assert_batches_equal(a: ImuBatch, b: ImuBatch) -> None:
    # Exact: decoding copies bytes, so there is no rounding at all.
    for name in (f.name for f in dataclasses.fields(ImuBatch) if f.name != "frame_id"):
        assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.frame_id == b.frame_id


# --------------------------------------------------------------------------------------------
# decode


def test_decode_matches_rosbags_for_every_frame_id_length() -> None:
    rng = np.random.default_rng(20240611)
    frames = ["f" * k for k in FRAME_LENGTHS for _ in range(3)]
    raws = []
    for frame in frames:
        one = _random_imu_batch(1, rng, frame)
        raws.append(_serialize(_rosbags_imu(one, 0), IMU))

    batch = cdr.decode_imu_batch(raws)

    assert len(batch) == len(raws)
    assert batch.frame_id == frames
    for i, raw in enumerate(raws):
        ref: Any = _store().deserialize_cdr(raw, IMU)
        stamp = ref.header.stamp
        assert batch.stamp_ns[i] == stamp.sec * 1_000_000_000 + stamp.nanosec
        q = ref.orientation
        assert_array_equal(batch.orientation[i], [q.x, q.y, q.z, q.w])
        w = ref.angular_velocity
        assert_array_equal(batch.angular_velocity[i], [w.x, w.y, w.z])
        a = ref.linear_acceleration
        assert_array_equal(batch.linear_acceleration[i], [a.x, a.y, a.z])
        assert_array_equal(batch.orientation_cov[i], ref.orientation_covariance)
        assert_array_equal(batch.angular_velocity_cov[i], ref.angular_velocity_covariance)
        assert_array_equal(batch.linear_acceleration_cov[i], ref.linear_acceleration_covariance)
        assert batch.frame_ids()[i] == ref.header.frame_id


def test_decode_common_frame_is_one_string_and_arrays_are_contiguous() -> None:
    rng = np.random.default_rng(1)
    batch = _random_imu_batch(50, rng, "imu_link")
    raws = [memoryview(r) for r in cdr.encode_imu_batch(batch)]  # memoryviews are accepted too

    out = cdr.decode_imu_batch(raws)

    assert out.frame_id == "imu_link"
    _assert_batches_equal(out, batch)
    assert out.stamp_ns.dtype == np.int64
    assert out.orientation.shape == (50, 4)
    assert out.linear_acceleration_cov.shape == (50, 9)
    assert all(getattr(out, f).flags.c_contiguous for f in ("orientation", "angular_velocity", "linear_acceleration"))


def test_decode_empty_input() -> None:
    out = cdr.decode_imu_batch([])
    assert len(out) == 0
    assert out.frame_id == ""
    assert out.orientation.shape == (0, 4)


def test_decode_tolerates_trailing_padding_like_rosbags() -> None:
    raw = cdr.encode_imu_batch(_random_imu_batch(1, np.random.default_rng(2), "ab"))[0]
    padded = raw + b"\x00\x00\x00"
    _store().deserialize_cdr(padded, IMU)  # rosbags accepts up to 3 bytes of padding
    assert_array_equal(cdr.decode_imu_batch([padded]).orientation, cdr.decode_imu_batch([raw]).orientation)


def _good_raw(frame: str = "imu") -> bytes:
    return cdr.encode_imu_batch(_random_imu_batch(1, np.random.default_rng(3), frame))[0]


@pytest.mark.parametrize(
    ("make_bad", "reason_part"),
    [
        (lambda r: r[:3], "shorter than the 4-byte CDR header"),
        (lambda r: r[:-8], "truncated"),
        (lambda r: r + bytes(8), "longer than an Imu"),
        (lambda r: b"\x00\x07" + r[2:], "unknown CDR encapsulation"),
        (lambda r: r[:12] + b"\x00\x00\x00\x00" + r[16:], "length field is 0"),
        (lambda r: r[:12] + b"\xff\xff\x00\x00" + r[16:], "runs past the end"),
        (lambda r: r[:19] + b"X" + r[20:], "lacks its NUL terminator"),
        (lambda r: r[:16] + b"\xff\xfe\xfd" + r[19:], "not valid UTF-8"),
        (lambda r: r[:4] + struct.pack("<iI", 2**31 - 1, 10**9) + r[12:], "carries past the int32 seconds"),
    ],
)
def test_decode_rejects_malformed_messages_naming_the_index(make_bad: Callable[[bytes], bytes], reason_part: str) -> None:
    good = _good_raw("imu")  # frame "imu\0" ends exactly at body offset 16
    bad = make_bad(good)
    raws = [good, good, bad, good]

    with pytest.raises(BagError, match=r"Imu message 2 cannot be decoded") as info:
        cdr.decode_imu_batch(raws)
    assert reason_part in str(info.value)

    one = cdr.decode_imu_message(bad)  # the live node's decoder refuses it for the same reason
    assert isinstance(one, str) and one == str(info.value).split(": ", 1)[1].split("; check")[0]
    assert reason_part in one

    buf, offsets, lengths = cdr.join_raw(raws)
    result = cdr.decode_imu_buffer(buf, offsets, lengths)
    assert result.rejected_index.tolist() == [2]
    assert reason_part in result.rejected_reason[0]
    assert result.accepted_index.tolist() == [0, 1, 3]
    assert len(result.batch) == 3
    assert result.n_input == 4


def test_decode_rejects_big_endian_cdr() -> None:
    batch = _random_imu_batch(1, np.random.default_rng(4), "imu")
    be = _serialize(_rosbags_imu(batch, 0), IMU, little_endian=False)
    assert be[:2] == b"\x00\x00"
    with pytest.raises(BagError, match=r"Imu message 1 cannot be decoded: big-endian CDR"):
        cdr.decode_imu_batch([_good_raw(), be])


def test_decode_one_message_refuses_big_endian_too() -> None:
    batch = _random_imu_batch(1, np.random.default_rng(4), "imu")
    be = _serialize(_rosbags_imu(batch, 0), IMU, little_endian=False)
    reason = cdr.decode_imu_message(be)
    assert isinstance(reason, str) and reason.startswith("big-endian CDR")


@pytest.mark.parametrize("frame_len", FRAME_LENGTHS)
def test_decode_one_message_gives_what_the_batch_decoder_gives(frame_len: int) -> None:
    """The live node decodes one message at a time; the replay in bulk. Same numbers, bit for bit."""
    rng = np.random.default_rng(40 + frame_len)
    frame = "é" * (frame_len // 2) + "f" * (frame_len % 2)  # multi-byte UTF-8 moves the alignment
    batch = _random_imu_batch(6, rng, frame)
    raws = cdr.encode_imu_batch(batch)
    raws[-1] = raws[-1] + b"\x00\x00\x00"  # trailing padding, as rosbags tolerates
    decoded = cdr.decode_imu_batch(raws)
    for i, raw in enumerate(raws):
        one = cdr.decode_imu_message(raw)
        assert isinstance(one, cdr.ImuSample), one
        assert one.stamp_ns == int(decoded.stamp_ns[i]) and one.frame_id == frame
        assert one.orientation == tuple(decoded.orientation[i])
        assert one.orientation_cov0 == decoded.orientation_cov[i, 0]
        assert one.angular_velocity == tuple(decoded.angular_velocity[i])
        assert one.linear_acceleration == tuple(decoded.linear_acceleration[i])


@pytest.mark.parametrize("frame", ["", "npts", "patient_frame"])
def test_live_templates_give_the_batch_encoders_bytes(frame: str) -> None:
    rng = np.random.default_rng(41)
    n = 5
    stamps = rng.integers(-(2**31) * 10**9, 2**31 * 10**9, size=n)
    linear, angular = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    names = ["q1", "q2", "q3"]
    accel, state = cdr.accel_stamped_template(frame), cdr.joint_state_template(frame, names)
    got_accel = [accel.encode(int(stamps[i]), (*linear[i], *angular[i])) for i in range(n)]
    got_state = [state.encode(int(stamps[i]), linear[i], angular[i]) for i in range(n)]
    # Each result is its own bytes: encoding the next message does not change the last one.
    assert got_accel == cdr.encode_accel_stamped_batch(stamps, frame, linear, angular)
    assert got_state == cdr.encode_joint_state_batch(stamps, frame, names, linear, angular)
    with pytest.raises(ValueError, match="zip"):
        state.encode(0, linear[0])  # a run missing


def test_decode_buffer_with_gaps_and_mixed_frames() -> None:
    rng = np.random.default_rng(5)
    batch = _random_imu_batch(len(FRAME_LENGTHS), rng, ["z" * k for k in FRAME_LENGTHS])
    raws = cdr.encode_imu_batch(batch)
    # Messages at arbitrary (unaligned) offsets with junk between them, as in an mcap chunk.
    parts, offsets = [], []
    pos = 0
    for raw in raws:
        junk = bytes(rng.integers(0, 256, size=int(rng.integers(1, 30)), dtype=np.uint8))
        parts += [junk, raw]
        offsets.append(pos + len(junk))
        pos += len(junk) + len(raw)
    result = cdr.decode_imu_buffer(b"".join(parts), np.array(offsets), np.array([len(r) for r in raws]))
    assert result.rejected_index.size == 0
    _assert_batches_equal(result.batch, batch)


def test_select_keeps_frames_consistent() -> None:
    batch = _random_imu_batch(4, np.random.default_rng(6), ["a", "b", "a", "a"])
    picked = batch.select(np.array([0, 2, 3]))
    assert picked.frame_id == "a"
    assert_array_equal(picked.stamp_ns, batch.stamp_ns[[0, 2, 3]])


# --------------------------------------------------------------------------------------------
# encode: byte equality with rosbags serialize_cdr


@pytest.mark.parametrize("frame_len", FRAME_LENGTHS)
def test_encode_imu_is_byte_identical_to_rosbags(frame_len: int) -> None:
    rng = np.random.default_rng(100 + frame_len)
    batch = _random_imu_batch(20, rng, "q" * frame_len)
    ours = cdr.encode_imu_batch(batch)
    assert ours == [_serialize(_rosbags_imu(batch, i), IMU) for i in range(len(batch))]


def test_encode_imu_with_per_message_frames() -> None:
    batch = _random_imu_batch(9, np.random.default_rng(7), ["x" * (i % 5) for i in range(9)])
    ours = cdr.encode_imu_batch(batch)
    assert ours == [_serialize(_rosbags_imu(batch, i), IMU) for i in range(9)]
    _assert_batches_equal(cdr.decode_imu_batch(ours), batch)


def test_encode_imu_rejects_stamp_outside_int32_seconds() -> None:
    batch = _random_imu_batch(1, np.random.default_rng(8), "a")
    late = dataclasses.replace(batch, stamp_ns=np.array([2**31 * 10**9]))
    with pytest.raises(BagError, match="int32 seconds"):
        cdr.encode_imu_batch(late)


@pytest.mark.parametrize("frame", ["", "base_link", "odom_123"])
def test_encode_accel_stamped_is_byte_identical_to_rosbags(frame: str) -> None:
    rng = np.random.default_rng(9)
    n = 12
    stamps = rng.integers(0, 2**31 * 10**9, size=n)
    linear, angular = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    t = _store().types
    v3 = t["geometry_msgs/msg/Vector3"]
    expected = [
        _serialize(
            t["geometry_msgs/msg/AccelStamped"](
                _header(int(stamps[i]), frame), t["geometry_msgs/msg/Accel"](v3(*linear[i]), v3(*angular[i]))
            ),
            "geometry_msgs/msg/AccelStamped",
        )
        for i in range(n)
    ]
    assert cdr.encode_accel_stamped_batch(stamps, frame, linear, angular) == expected


@pytest.mark.parametrize(
    ("names", "with_effort"),
    [
        (["q1", "q2", "q3"], True),
        (["q1", "q2", "q3"], False),
        (["roll_joint"], True),
        (["a", "bb", "ccc", "dddd", "eeeee"], False),
        ([], False),
    ],
)
def test_encode_joint_state_is_byte_identical_to_rosbags(names: list[str], with_effort: bool) -> None:
    rng = np.random.default_rng(10)
    n, k = 7, len(names)
    stamps = rng.integers(0, 2**31 * 10**9, size=n)
    pos, vel, eff = rng.normal(size=(n, k)), rng.normal(size=(n, k)), rng.normal(size=(n, k))
    t = _store().types
    expected = [
        _serialize(
            t["sensor_msgs/msg/JointState"](
                _header(int(stamps[i]), "npts"),
                list(names),
                pos[i].copy(),
                vel[i].copy(),
                eff[i].copy() if with_effort else np.zeros(0),
            ),
            "sensor_msgs/msg/JointState",
        )
        for i in range(n)
    ]
    ours = cdr.encode_joint_state_batch(stamps, "npts", names, pos, vel, eff if with_effort else None)
    assert ours == expected


@pytest.mark.parametrize(
    ("dims", "width"),
    [((), 6), ((("rows", 2, 6), ("cols", 3, 3)), 6), ((("psd_m2_s4_per_hz", 0, 0),), 0)],
)
def test_encode_float64_multiarray_is_byte_identical_to_rosbags(dims: tuple[tuple[str, int, int], ...], width: int) -> None:
    rng = np.random.default_rng(11)
    data = rng.normal(size=(5, width))
    t = _store().types
    layout = [t["std_msgs/msg/MultiArrayDimension"](label, size, stride) for label, size, stride in dims]
    expected = [
        _serialize(
            t["std_msgs/msg/Float64MultiArray"](t["std_msgs/msg/MultiArrayLayout"](layout, 4), data[i].copy()),
            "std_msgs/msg/Float64MultiArray",
        )
        for i in range(5)
    ]
    assert cdr.encode_float64_multiarray(data, dims=dims, data_offset=4) == expected


def test_generic_fallback_round_trips_through_the_typestore() -> None:
    t = _store().types
    msg = t["std_msgs/msg/String"]("synthetic floor motion")
    raw = cdr.encode_message(msg, "std_msgs/msg/String")
    assert raw == _serialize(msg, "std_msgs/msg/String")
    decoded: Any = cdr.decode_message(raw, "std_msgs/msg/String")
    assert decoded.data == "synthetic floor motion"
    with pytest.raises(BagError, match="cannot decode a std_msgs/msg/String"):
        cdr.decode_message(raw[:6], "std_msgs/msg/String")
