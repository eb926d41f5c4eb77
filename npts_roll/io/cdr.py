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

The Imu decoders are in :mod:`npts_roll.io.cdr_imu`, the template encoders in
:mod:`npts_roll.io.cdr_encode`; their public names are importable from here.
Every encoder is tested for byte equality with ``Typestore.serialize_cdr`` and the decoder for
equality with ``Typestore.deserialize_cdr`` (``test/test_cdr.py``).
"""

from __future__ import annotations

from functools import lru_cache
from typing import TYPE_CHECKING, Final

from npts_roll.core.errors import BagError
from npts_roll.io.cdr_encode import (
    CDR_LE_HEADER,
    PackedMessages,
    StampedTemplate,
    accel_stamped_template,
    encode_accel_stamped_batch,
    encode_float64_multiarray,
    encode_imu_batch,
    encode_joint_state_batch,
    joint_state_template,
    pack_accel_stamped,
    pack_imu,
    pack_joint_state,
)
from npts_roll.io.cdr_imu import (
    IMU_MSGTYPE,
    IMU_STATUS_REASONS,
    ImuBatch,
    ImuDecodeResult,
    ImuSample,
    ImuStatus,
    decode_imu_batch,
    decode_imu_buffer,
    decode_imu_message,
    join_raw,
)

if TYPE_CHECKING:
    from rosbags.typesys.store import Typestore

__all__ = [
    "ACCEL_STAMPED_MSGTYPE",
    "CDR_LE_HEADER",
    "FLOAT64_MULTIARRAY_MSGTYPE",
    "IMU_MSGTYPE",
    "IMU_STATUS_REASONS",
    "JOINT_STATE_MSGTYPE",
    "ImuBatch",
    "ImuDecodeResult",
    "ImuSample",
    "ImuStatus",
    "PackedMessages",
    "StampedTemplate",
    "accel_stamped_template",
    "decode_imu_batch",
    "decode_imu_buffer",
    "decode_imu_message",
    "decode_message",
    "encode_accel_stamped_batch",
    "encode_float64_multiarray",
    "encode_imu_batch",
    "encode_joint_state_batch",
    "encode_message",
    "jazzy_typestore",
    "join_raw",
    "joint_state_template",
    "pack_accel_stamped",
    "pack_imu",
    "pack_joint_state",
]

ACCEL_STAMPED_MSGTYPE: Final = "geometry_msgs/msg/AccelStamped"
JOINT_STATE_MSGTYPE: Final = "sensor_msgs/msg/JointState"
FLOAT64_MULTIARRAY_MSGTYPE: Final = "std_msgs/msg/Float64MultiArray"


@lru_cache(maxsize=1)
def jazzy_typestore() -> Typestore:
    """The rosbags type store for ROS 2 Jazzy, built once (it takes tens of milliseconds)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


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
