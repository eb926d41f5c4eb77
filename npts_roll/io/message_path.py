"""Which Imu to read: the topic choice, Foxglove-style message paths, and nested Imus.

:func:`resolve_imu_path` picks the floor Imu of a bag (the named one, the only Imu topic,
``/floor/imu``, or the only Imu nested in another message); :class:`ImuExtractor` takes a nested
Imu out of its wrapper with the bag's own type definitions.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from npts_roll.core.errors import BagError
from npts_roll.io.bag_source import BagSource, _describe_topics, _detail
from npts_roll.io.cdr import IMU_MSGTYPE

if TYPE_CHECKING:

    from rosbags.interfaces.typing import Typesdict as Fielddefs

#: The IMU topic chosen when a bag has several Imu topics and none is named.
DEFAULT_IMU_TOPIC: Final = "/floor/imu"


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

