"""Bag reading and writing: real bags written into tmp_path, and bags rosbag2 itself wrote."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
import yaml
from numpy.testing import assert_array_equal

from npts_roll.core.errors import BagError
from npts_roll.io import bags, cdr
from npts_roll.io.cdr import ImuBatch

if TYPE_CHECKING:
    from collections.abc import Iterator, Mapping

IMU = "sensor_msgs/msg/Imu"
STRING = "std_msgs/msg/String"
T0_NS = 1_700_000_000_000_000_000
FIELDS = (
    "stamp_ns",
    "orientation",
    "orientation_cov",
    "angular_velocity",
    "angular_velocity_cov",
    "linear_acceleration",
    "linear_acceleration_cov",
)


def _imu(n: int, seed: int, frame: str = "floor_imu") -> ImuBatch:
    rng = np.random.default_rng(seed)
    return ImuBatch(
        stamp_ns=T0_NS + np.arange(n, dtype=np.int64) * 1_000_000 + rng.integers(0, 1000, size=n),
        orientation=rng.normal(size=(n, 4)),
        orientation_cov=rng.normal(size=(n, 9)),
        angular_velocity=rng.normal(size=(n, 3)),
        angular_velocity_cov=rng.normal(size=(n, 9)),
        linear_acceleration=rng.normal(size=(n, 3)),
        linear_acceleration_cov=rng.normal(size=(n, 9)),
        frame_id=frame,
    )


def _string_raw(text: str) -> bytes:
    return cdr.encode_message(cdr.jazzy_typestore().types[STRING](text), STRING)


def _assert_same_imu(a: ImuBatch, b: ImuBatch) -> None:
    for name in FIELDS:
        assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert a.frame_id == b.frame_id


def _write_imu_bag(
    path: Path,
    batch: ImuBatch,
    *,
    topic: str = "/floor/imu",
    log_time_ns: np.ndarray | None = None,
    **options: Any,
) -> np.ndarray:
    """Writes ``batch`` on ``topic`` plus a low-rate String topic; returns the Imu log times."""
    log = batch.stamp_ns + 250_000 if log_time_ns is None else log_time_ns
    with bags.write_bag(path, **options) as sink:
        sink.add_topic(topic, IMU)
        sink.add_topic("/status", STRING)
        sink.write_raw_batch(topic, log, cdr.encode_imu_batch(batch))
        for k in range(3):
            sink.write_raw("/status", int(log[0]) + k, _string_raw(f"status {k}"))
    return log


def _bag_with_topics(path: Path, topics: Mapping[str, str]) -> Path:
    imu_raw = cdr.encode_imu_batch(_imu(1, 0))[0]
    with bags.write_bag(path, storage="sqlite3") as sink:
        for k, (name, msgtype) in enumerate(topics.items()):
            sink.add_topic(name, msgtype)
            sink.write_raw(name, T0_NS + k, imu_raw if msgtype == IMU else _string_raw(name))
    return path


# --------------------------------------------------------------------------------------------
# round trips


STORAGE_COMPRESSION = [
    ("mcap", "none"),
    ("mcap", "chunk"),
    ("mcap", "file"),
    ("mcap", "message"),
    ("sqlite3", "none"),
    ("sqlite3", "file"),
    ("sqlite3", "message"),
]


@pytest.mark.parametrize(("storage", "compression"), STORAGE_COMPRESSION)
def test_imu_round_trip_is_exact(tmp_path: Path, storage: bags.StorageName, compression: bags.CompressionName) -> None:
    batch = _imu(1500, seed=1)
    path = tmp_path / "bag"
    log = _write_imu_bag(
        path,
        batch,
        storage=storage,
        compression=compression,
        custom_data={"synthetic": "true", "command": "npts-roll synth --seconds 1.5"},
    )

    with bags.open_bag(path) as source:
        assert source.storage == storage
        assert source.topics() == {"/floor/imu": IMU, "/status": STRING}
        assert source.topic_message_counts() == {"/floor/imu": 1500, "/status": 3}
        assert source.message_count == 1503
        assert source.start_ns == int(log[0])
        assert source.duration_ns == int(log[-1] - log[0])
        assert source.custom_data == {"synthetic": "true", "command": "npts-roll synth --seconds 1.5"}
        assert source.compression_mode == (compression if compression in ("file", "message") else None)
        read = bags.read_imu(source)

    assert read.topic == "/floor/imu"
    assert read.n_read == 1500
    assert read.rejected == ()
    _assert_same_imu(read.imu, batch)
    assert_array_equal(read.log_time_ns, log)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_split_bag_round_trip(tmp_path: Path, storage: bags.StorageName) -> None:
    batch = _imu(3000, seed=2)
    path = tmp_path / "split"
    log = _write_imu_bag(path, batch, storage=storage, max_file_size_bytes=250_000)

    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    files = meta["relative_file_paths"]
    assert len(files) >= 4  # 3000 x 324-byte messages in files of about 250 kB
    assert all((path / f).is_file() for f in files)
    assert sorted(p.name for p in path.iterdir()) == sorted([*files, "metadata.yaml"])
    assert sum(f["message_count"] for f in meta["files"]) == meta["message_count"] == 3003

    with bags.open_bag(path) as source:
        assert source.topic_message_counts() == {"/floor/imu": 3000, "/status": 3}
        assert source.duration_ns == int(log[-1] - log[0])
        read = bags.read_imu(source)
        raws = [m.rawdata for m in bags.iter_raw(source, ["/floor/imu"])]
    _assert_same_imu(read.imu, batch)
    assert_array_equal(read.log_time_ns, log)
    assert [bytes(r) for r in raws] == cdr.encode_imu_batch(batch)


@pytest.mark.parametrize("max_file_size_bytes", [None, 400_000])
def test_fast_mcap_path_matches_generic_iteration(tmp_path: Path, max_file_size_bytes: int | None) -> None:
    """read_imu's own mcap chunk reader gives what rosbags' iteration plus decode_imu_batch gives."""
    a, b = _imu(2000, seed=3, frame="a"), _imu(2000, seed=4, frame="b")
    rng = np.random.default_rng(5)
    log_a = T0_NS + rng.permutation(2000).astype(np.int64) * 1_000_000  # written out of order
    log_b = log_a + 500_000
    path = tmp_path / "two"
    with bags.write_bag(path, storage="mcap", compression="chunk", max_file_size_bytes=max_file_size_bytes) as sink:
        sink.add_topic("/floor/imu", IMU)
        sink.add_topic("/cot/imu", IMU)
        for raw_a, raw_b, ta, tb in zip(cdr.encode_imu_batch(a), cdr.encode_imu_batch(b), log_a, log_b, strict=True):
            sink.write_raw("/floor/imu", int(ta), raw_a)
            sink.write_raw("/cot/imu", int(tb), raw_b)
    assert len(list(path.glob("*.mcap"))) == (1 if max_file_size_bytes is None else 4)

    with bags.open_bag(path) as source:
        fast = bags.read_imu(source, "/cot/imu")
        generic = [(m.log_time_ns, m.rawdata) for m in bags.iter_raw(source, ["/cot/imu"])]
        every_time = [m.log_time_ns for m in bags.iter_raw(source)]

    order = np.argsort(log_b)
    assert_array_equal(fast.log_time_ns, log_b[order])  # log-time order across chunks and files
    assert_array_equal([t for t, _ in generic], log_b[order])
    assert every_time == sorted(every_time)
    _assert_same_imu(fast.imu, cdr.decode_imu_batch([r for _, r in generic]))
    _assert_same_imu(fast.imu, b.select(order))


@pytest.mark.parametrize(("storage", "compression"), [("mcap", "none"), ("mcap", "chunk"), ("sqlite3", "none")])
def test_batch_writes_give_the_same_files_as_rosbags_per_message_writes(
    tmp_path: Path, storage: bags.StorageName, compression: bags.CompressionName
) -> None:
    batch = _imu(7000, seed=18)  # about 2.3 MB: several 1 MiB mcap chunks
    raws = cdr.encode_imu_batch(batch)
    files = {}
    for mode in ("loop", "batch"):
        path = tmp_path / mode / "bag"  # same bag name: the file name is inside metadata
        with bags.write_bag(path, storage=storage, compression=compression) as sink:
            sink.add_topic("/floor/imu", IMU)
            sink.add_topic("/status", STRING)
            sink.write_raw("/status", 5, _string_raw("first"))
            if mode == "loop":
                for t, raw in zip(batch.stamp_ns.tolist(), raws, strict=True):
                    sink.write_raw("/floor/imu", t, raw)
            else:
                sink.write_raw_batch("/floor/imu", batch.stamp_ns, raws)
            sink.write_raw("/status", int(batch.stamp_ns[-1]), _string_raw("last"))
        files[mode] = {p.name: p.read_bytes() for p in path.iterdir()}
    assert files["batch"] == files["loop"]


def test_iter_raw_merges_topics_in_log_time_order(tmp_path: Path) -> None:
    path = tmp_path / "bag"
    log = _write_imu_bag(path, _imu(10, seed=6), storage="sqlite3")
    with bags.open_bag(path) as source:
        everything = list(bags.iter_raw(source))
        status_only = list(bags.iter_raw(source, "/status"))
        with pytest.raises(BagError, match=r"has no topic /nope; topics present: /floor/imu \[sensor_msgs/msg/Imu\]"):
            list(bags.iter_raw(source, ["/nope"]))
    times = [m.log_time_ns for m in everything]
    assert times == sorted(times)
    assert len(everything) == 13
    assert [m.topic for m in status_only] == ["/status"] * 3
    assert status_only[0].msgtype == STRING
    assert status_only[0].log_time_ns == int(log[0])
    assert bytes(status_only[1].rawdata) == _string_raw("status 1")


def test_ros1_bag_round_trip(tmp_path: Path) -> None:
    batch = _imu(800, seed=7)
    raws = cdr.encode_imu_batch(batch)
    log = batch.stamp_ns + 1000
    path = tmp_path / "floor.bag"
    messages = [("/floor/imu", int(t), r) for t, r in zip(log, raws, strict=True)]
    messages.append(("/status", int(log[5]), _string_raw("ros1")))
    written = bags.write_ros1_bag(path, {"/floor/imu": IMU, "/status": STRING}, messages)
    assert written == 801

    with bags.open_bag(path) as source:
        assert source.storage == "rosbag1"
        assert source.is_ros1
        assert source.topics() == {"/floor/imu": IMU, "/status": STRING}
        assert source.message_count == 801
        assert source.start_ns == int(log[0])
        assert source.duration_ns == int(log[-1] - log[0])
        read = bags.read_imu(source)
        # iter_raw hands out ROS 2 CDR (the ROS 1 header's seq dropped), byte for byte the input.
        cdr_raws = [bytes(m.rawdata) for m in bags.iter_raw(source, ["/floor/imu"])]
        status = [bytes(m.rawdata) for m in bags.iter_raw(source, ["/status"])]
    _assert_same_imu(read.imu, batch)
    assert_array_equal(read.log_time_ns, log)
    assert cdr_raws == raws
    assert status == [_string_raw("ros1")]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bare_storage_file_and_directory_without_metadata(tmp_path: Path, storage: bags.StorageName) -> None:
    batch = _imu(300, seed=8)
    _write_imu_bag(tmp_path / "bag", batch, storage=storage)
    (storage_file,) = [p for p in (tmp_path / "bag").iterdir() if p.name != "metadata.yaml"]
    bare = tmp_path / storage_file.name
    shutil.copy(storage_file, bare)
    (tmp_path / "bag" / "metadata.yaml").unlink()

    for target in (bare, tmp_path / "bag"):  # the file itself, and a folder holding only it
        with bags.open_bag(target) as source:
            assert source.topics() == {"/floor/imu": IMU, "/status": STRING}
            assert source.topic_message_counts()["/floor/imu"] == 300
            _assert_same_imu(bags.read_imu(source).imu, batch)


# --------------------------------------------------------------------------------------------
# rejected messages and lost messages


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_undecodable_messages_are_counted_not_dropped(tmp_path: Path, storage: bags.StorageName) -> None:
    batch = _imu(20, seed=9)
    raws = cdr.encode_imu_batch(batch)
    store = cdr.jazzy_typestore()
    big_endian = bytes(store.serialize_cdr(store.deserialize_cdr(raws[4], IMU), IMU, little_endian=False))
    raws[4] = big_endian
    raws[9] = raws[9][:100]
    raws[15] = b"\x00\x01\x00\x00garbage"
    log = batch.stamp_ns + 7
    path = tmp_path / "bad"
    with bags.write_bag(path, storage=storage) as sink:
        sink.add_topic("/floor/imu", IMU)
        sink.write_raw_batch("/floor/imu", log, raws)

    with bags.open_bag(path) as source:
        read = bags.read_imu(source)

    assert read.n_read == 20
    assert read.n_accepted == 17
    assert [r.index for r in read.rejected] == [4, 9, 15]
    assert [r.log_time_ns for r in read.rejected] == [int(log[i]) for i in (4, 9, 15)]
    assert "big-endian" in read.rejected[0].reason
    assert "truncated" in read.rejected[1].reason
    assert sum(read.rejected_by_reason().values()) == 3
    keep = np.array([i for i in range(20) if i not in (4, 9, 15)])
    _assert_same_imu(read.imu, batch.select(keep))
    assert_array_equal(read.log_time_ns, log[keep])


def test_fewer_messages_than_metadata_lists_is_an_error(tmp_path: Path) -> None:
    path = tmp_path / "bag"
    _write_imu_bag(path, _imu(50, seed=10), storage="sqlite3")
    meta_path = path / "metadata.yaml"
    meta = yaml.safe_load(meta_path.read_text())
    for entry in meta["rosbag2_bagfile_information"]["topics_with_message_count"]:
        if entry["topic_metadata"]["name"] == "/floor/imu":
            entry["message_count"] += 5
    meta_path.write_text(yaml.safe_dump(meta))
    with bags.open_bag(path) as source, pytest.raises(BagError, match="lists 55 messages on /floor/imu but only 50"):
        bags.read_imu(source)


# --------------------------------------------------------------------------------------------
# topic discovery


def test_single_imu_topic_is_found_whatever_its_name(tmp_path: Path) -> None:
    path = _bag_with_topics(tmp_path / "b", {"/imu/data": IMU, "/status": STRING})
    with bags.open_bag(path) as source:
        assert bags.find_imu_topic(source) == "/imu/data"
        assert bags.read_imu(source).topic == "/imu/data"


def test_several_imu_topics_default_to_floor_imu(tmp_path: Path) -> None:
    path = _bag_with_topics(tmp_path / "b", {"/cot/imu": IMU, "/floor/imu": IMU, "/status": STRING})
    with bags.open_bag(path) as source:
        assert bags.find_imu_topic(source) == "/floor/imu"
        assert bags.find_imu_topic(source, "/cot/imu") == "/cot/imu"


def test_several_imu_topics_without_floor_imu_is_an_error_listing_them(tmp_path: Path) -> None:
    path = _bag_with_topics(tmp_path / "b", {"/a/imu": IMU, "/b/imu": IMU, "/status": STRING})
    with bags.open_bag(path) as source, pytest.raises(BagError) as info:
        bags.find_imu_topic(source)
    text = str(info.value)
    assert "several sensor_msgs/msg/Imu topics (/a/imu, /b/imu)" in text
    assert "/a/imu [sensor_msgs/msg/Imu], /b/imu [sensor_msgs/msg/Imu], /status [std_msgs/msg/String]" in text
    assert "\n" not in text


def test_named_topic_must_exist_and_be_imu(tmp_path: Path) -> None:
    path = _bag_with_topics(tmp_path / "b", {"/floor/imu": IMU, "/status": STRING})
    with bags.open_bag(path) as source:
        with pytest.raises(BagError, match=r"has no topic /imu; topics present: /floor/imu \[sensor_msgs/msg/Imu\]"):
            bags.find_imu_topic(source, "/imu")
        with pytest.raises(BagError, match=r"topic /status .* carries std_msgs/msg/String, not sensor_msgs/msg/Imu"):
            bags.read_imu(source, "/status")


def test_bag_without_imu_topic_is_an_error_listing_topics(tmp_path: Path) -> None:
    path = _bag_with_topics(tmp_path / "b", {"/chatter": STRING})
    with (
        bags.open_bag(path) as source,
        pytest.raises(BagError, match=r"no sensor_msgs/msg/Imu topic; topics present: /chatter \[std_msgs/msg/String\]"),
    ):
        bags.read_imu(source)


# --------------------------------------------------------------------------------------------
# errors a user can cause


def _one_line_bag_error(path: Path, *, allow_empty: bool = False) -> str:
    with pytest.raises(BagError) as info:
        bags.open_bag(path, allow_empty=allow_empty)
    text = str(info.value)
    assert "\n" not in text
    return text


def test_missing_path(tmp_path: Path) -> None:
    assert "does not exist; pass a rosbag2 directory" in _one_line_bag_error(tmp_path / "nope")


@pytest.mark.parametrize("name", ["junk.mcap", "junk.db3", "junk.bag", "junk.txt", "junk"])
def test_garbage_file_is_not_a_bag(tmp_path: Path, name: str) -> None:
    path = tmp_path / name
    path.write_bytes(np.random.default_rng(11).integers(0, 256, size=4000, dtype=np.uint8).tobytes())
    text = _one_line_bag_error(path)
    assert str(path) in text
    assert "not a" in text or "damaged" in text


def test_misnamed_mcap_says_what_it_looks_like(tmp_path: Path) -> None:
    _write_imu_bag(tmp_path / "bag", _imu(5, seed=12), storage="mcap")
    (storage_file,) = (tmp_path / "bag").glob("*.mcap")
    renamed = tmp_path / "recording.dat"
    shutil.copy(storage_file, renamed)
    assert "looks like a .mcap file" in _one_line_bag_error(renamed)


@pytest.mark.parametrize(("storage", "cut"), [("mcap", 0.5), ("mcap", 0.999), ("sqlite3", 0.5)])
def test_truncated_files_are_reported(tmp_path: Path, storage: bags.StorageName, cut: float) -> None:
    path = tmp_path / "bag"
    _write_imu_bag(path, _imu(4000, seed=13), storage=storage)
    (storage_file,) = [p for p in path.iterdir() if p.name != "metadata.yaml"]
    data = storage_file.read_bytes()
    storage_file.write_bytes(data[: int(len(data) * cut)])
    bare = tmp_path / storage_file.name
    shutil.copy(storage_file, bare)
    for target in (path, bare):
        text = _one_line_bag_error(target)
        assert "cannot read bag" in text
        assert "truncated" in text or "damaged" in text


def _corrupt_second_zstd_frame(path: Path) -> None:
    (storage_file,) = path.glob("*.mcap")
    data = bytearray(storage_file.read_bytes())
    magic = b"\x28\xb5\x2f\xfd"  # zstd frame magic: every compressed chunk starts with it
    first = data.find(magic)
    second = data.find(magic, first + 1)
    assert first > 0 and second > first
    data[second : second + 4] = b"\x00\x00\x00\x00"
    storage_file.write_bytes(bytes(data))


def test_damage_found_while_reading_is_a_bag_error(tmp_path: Path) -> None:
    from npts_roll.io.imu_stream import iter_imu_chunks

    path = tmp_path / "bag"
    _write_imu_bag(path, _imu(8000, seed=14), storage="mcap", compression="chunk")  # several chunks
    _corrupt_second_zstd_frame(path)
    with bags.open_bag(path) as source:  # the index is intact, so opening works
        with pytest.raises(BagError, match="is damaged") as whole:
            bags.read_imu(source)  # the fast mcap path
        with pytest.raises(BagError, match="is damaged") as streamed:
            for _ in iter_imu_chunks(source, [bags.resolve_imu_path(source, None)]):  # the streaming replay's
                pass
        with pytest.raises(BagError, match=r"is damaged: reading stopped after \d+ messages"):
            for _ in bags.iter_raw(source):  # rosbags' own iteration
                pass
    # One wording for one damage, whichever mcap reader found it (mcap_read.damaged_bag).
    assert str(streamed.value) == str(whole.value)


def _malform_first_message_record(path: Path) -> None:
    """Give the first Message record of the first chunk a length past the chunk's end, CRC zeroed.

    MCAP layout (https://mcap.dev/spec): magic (8), then records op u8, length u64, content; a
    Chunk (op 0x06) holds start/end times (16), uncompressed size (8), CRC u32 (0: not checked),
    compression (u32 length + string), records length u64, then its records.
    """
    (storage_file,) = path.glob("*.mcap")
    data = bytearray(storage_file.read_bytes())
    p = 8
    while data[p] != 0x06:
        p += 9 + int.from_bytes(data[p + 1 : p + 9], "little")
    crc_at = p + 9 + 24
    data[crc_at : crc_at + 4] = b"\x00\x00\x00\x00"
    comp_len = int.from_bytes(data[crc_at + 4 : crc_at + 8], "little")
    assert comp_len == 0, "the chunk must be uncompressed"
    q = crc_at + 8 + 8  # the chunk's first record
    while data[q] != 0x05:
        q += 9 + int.from_bytes(data[q + 1 : q + 9], "little")
    data[q + 1 : q + 9] = (1 << 40).to_bytes(8, "little")
    storage_file.write_bytes(bytes(data))


def test_a_malformed_record_in_a_chunk_is_a_bag_error_from_both_mcap_readers(tmp_path: Path) -> None:
    from npts_roll.io.imu_stream import iter_imu_chunks

    path = tmp_path / "bag"
    _write_imu_bag(path, _imu(2000, seed=15), storage="mcap")
    _malform_first_message_record(path)
    with bags.open_bag(path) as source:
        with pytest.raises(BagError) as whole:
            bags.read_imu(source)  # the fast mcap path
        with pytest.raises(BagError) as streamed:
            for _ in iter_imu_chunks(source, [bags.resolve_imu_path(source, None)]):  # the streaming replay's
                pass
    (storage_file,) = path.glob("*.mcap")
    # Each names the bag as damaged and the malformed record, and says what to do (bag_source._read_hint).
    assert str(whole.value).startswith(f"bag {path} is damaged: chunk at byte ")
    assert f"of {storage_file} holds a malformed record; " in str(whole.value)
    assert str(streamed.value).startswith(f"bag {path} is damaged: a chunk holds a malformed record; ")
    assert str(whole.value).split("record; ", 1)[1] == str(streamed.value).split("record; ", 1)[1]


def test_empty_bag(tmp_path: Path) -> None:
    path = tmp_path / "empty"
    with bags.write_bag(path) as sink:
        sink.add_topic("/floor/imu", IMU)
    text = _one_line_bag_error(path)
    assert "holds no messages (topics: /floor/imu [sensor_msgs/msg/Imu])" in text
    with bags.open_bag(path, allow_empty=True) as source:
        assert source.message_count == 0
        assert source.duration_ns == 0
        read = bags.read_imu(source)
    assert read.n_read == 0
    assert len(read.imu) == 0


def test_directory_without_a_bag(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("not a bag")
    assert "holds no bag" in _one_line_bag_error(tmp_path)


def test_directory_with_several_storage_files_but_no_metadata(tmp_path: Path) -> None:
    path = tmp_path / "split"
    _write_imu_bag(path, _imu(2000, seed=15), storage="mcap", max_file_size_bytes=200_000)
    (path / "metadata.yaml").unlink()
    assert "ros2 bag reindex" in _one_line_bag_error(path)


def test_compressed_storage_file_alone(tmp_path: Path) -> None:
    path = tmp_path / "bag"
    _write_imu_bag(path, _imu(10, seed=16), storage="mcap", compression="file")
    (compressed,) = path.glob("*.mcap.zstd")
    assert "open the bag directory" in _one_line_bag_error(compressed)


def test_missing_storage_file(tmp_path: Path) -> None:
    path = tmp_path / "bag"
    _write_imu_bag(path, _imu(10, seed=17), storage="sqlite3")
    for p in path.glob("*.db3"):
        p.unlink()
    assert "files are missing" in _one_line_bag_error(path)


def test_writer_errors(tmp_path: Path) -> None:
    (tmp_path / "taken").mkdir()
    with pytest.raises(BagError, match="already exists"):
        bags.write_bag(tmp_path / "taken")
    with pytest.raises(BagError, match="use storage='mcap'"):
        bags.write_bag(tmp_path / "x", storage="sqlite3", compression="chunk")
    with bags.write_bag(tmp_path / "ok") as sink:
        with pytest.raises(BagError, match="not a ROS 2 Jazzy type"):
            sink.add_topic("/t", "sensor_msgs/Imu")
        with pytest.raises(BagError, match=r"call add_topic\('/t', msgtype\) first"):
            sink.write_raw("/t", 1, b"")
    with pytest.raises(BagError, match="custom_data"):
        bags.write_bag(tmp_path / "y", custom_data={"n": 3})  # type: ignore[dict-item]


def test_writer_aborts_on_error_and_leaves_nothing(tmp_path: Path) -> None:
    path = tmp_path / "aborted"
    with pytest.raises(RuntimeError), bags.write_bag(path) as sink:
        sink.add_topic("/floor/imu", IMU)
        sink.write_raw("/floor/imu", 1, cdr.encode_imu_batch(_imu(1, 0))[0])
        raise RuntimeError
    assert not path.exists()


# --------------------------------------------------------------------------------------------
# interoperability with bags rosbag2 itself wrote


#: rosbag2-written bags kept in the repo (see test/data/rosbag2-interop/PROVENANCE.md).
INTEROP = Path(__file__).resolve().parent / "data" / "rosbag2-interop"

#: Bags under the interop folder that are *meant* to fail, with the reason.
EXPECTED_UNREADABLE = {
    "head/rosbag2_tests/resources/mcap/wrong_rmw_test": "written with a bogus serialization format on purpose",
    "head/rosbag2_tests/resources/sqlite3/wrong_rmw_test": "written with a bogus serialization format on purpose",
    "hist/test_v1": "metadata version 1 (2018) is older than rosbags reads",
}


def _interop_dirs() -> Iterator[str]:
    for meta in sorted(INTEROP.rglob("metadata.yaml")):
        yield meta.parent.relative_to(INTEROP).as_posix()


def test_the_rosbag2_bags_are_in_the_repo() -> None:
    """Kept in test/data so that a fresh clone runs every interop test: an empty folder would turn the
    parametrised tests below into a silent empty set."""
    dirs = set(_interop_dirs())
    assert len(dirs) == 28, sorted(dirs)  # the bag directories PROVENANCE.md lists, as copied
    assert set(EXPECTED_UNREADABLE) <= dirs


def _metadata_counts(bag_dir: Path) -> dict[str, int]:
    info = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return {t["topic_metadata"]["name"]: int(t["message_count"]) for t in info["topics_with_message_count"]}


@pytest.mark.parametrize("rel", [r for r in _interop_dirs() if r not in EXPECTED_UNREADABLE])
def test_rosbag2_written_bags_read_as_their_metadata_states(rel: str) -> None:
    bag_dir = INTEROP / rel
    info = yaml.safe_load((bag_dir / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    expected_counts = _metadata_counts(bag_dir)
    expected_types = {t["topic_metadata"]["name"]: t["topic_metadata"]["type"] for t in info["topics_with_message_count"]}

    with bags.open_bag(bag_dir, allow_empty=True) as source:
        assert source.topics() == expected_types
        assert source.topic_message_counts() == expected_counts
        assert source.message_count == int(info["message_count"])
        if source.message_count:
            assert source.start_ns == int(info["starting_time"]["nanoseconds_since_epoch"])
            assert source.duration_ns == int(info["duration"]["nanoseconds"])
        # Every message the metadata lists is delivered (rosbags alone yields none for some).
        read: dict[str, int] = {}
        for message in bags.iter_raw(source):
            read[message.topic] = read.get(message.topic, 0) + 1
        assert {t: read.get(t, 0) for t in expected_counts} == expected_counts
        with pytest.raises(BagError, match="no sensor_msgs/msg/Imu topic; topics present: "):
            bags.find_imu_topic(source)


@pytest.mark.parametrize("rel", sorted(EXPECTED_UNREADABLE))
def test_rosbag2_bags_meant_to_fail_give_one_line_bag_errors(rel: str) -> None:
    assert "cannot read bag" in _one_line_bag_error(INTEROP / rel, allow_empty=True)


def test_rosbag2_empty_bag_is_reported_as_empty() -> None:
    text = _one_line_bag_error(INTEROP / "head/ros2bag/test/resources/empty_bag")
    assert "holds no messages" in text
    assert "/rosout [rcl_interfaces/msg/Log]" in text


@pytest.mark.parametrize(
    "rel",
    [
        "head/rosbag2_cpp/test/rosbag2_cpp/bags/only_topics.mcap",
        "head/rosbag2_cpp/test/rosbag2_cpp/bags/topics_and_services.mcap",
        "head/rosbag2_cpp/test/rosbag2_cpp/bags/topics_and_services.db3",
        "head/rosbag2_py/test/resources/mcap/talker/talker.mcap",
        "head/rosbag2_py/test/resources/sqlite3/talker/talker.db3",
    ],
)
def test_rosbag2_written_bare_files_read_as_their_index_states(rel: str) -> None:
    path = INTEROP / rel
    assert path.exists(), f"{rel} is missing from test/data/rosbag2-interop (kept in the repo)"
    with bags.open_bag(path, allow_empty=True) as source:
        counts = source.topic_message_counts()
        read: dict[str, int] = {}
        for message in bags.iter_raw(source):
            read[message.topic] = read.get(message.topic, 0) + 1
        assert {t: read.get(t, 0) for t in counts} == counts
        assert sum(counts.values()) == source.message_count
        if path.parent.joinpath("metadata.yaml").is_file():
            assert counts == {k: v for k, v in _metadata_counts(path.parent).items() if k in counts}


# --- an Imu nested in a vendor message -----------------------------------------------------------

VENDOR_IMU = "std_msgs/Header header\nfloat64 temperature\nsensor_msgs/Imu imu\n"
VENDOR_OUTER = "std_msgs/Header header\nfloat64 speed\nvendor_msgs/ImuStamped data\n"
N_NESTED = 50


def _vendor_store() -> Any:
    """A type store of the writer's own: the reader never sees it, only the bag's definitions."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    store.register(get_types_from_msg(VENDOR_IMU, "vendor_msgs/msg/ImuStamped"))
    store.register(get_types_from_msg(VENDOR_OUTER, "vendor_msgs/msg/Outer"))
    return store


def _vendor_messages(store: Any, *, two_deep: bool, n: int = N_NESTED, period_ns: int = 10_000_000) -> list[tuple[int, bytes]]:
    """(log time, CDR) of n wrappers (100 Hz by default); message i holds az = 9.81 + i / 100, gx = i / 1000."""
    t = store.types
    out = []
    for i in range(n):
        stamp = t["builtin_interfaces/msg/Time"](*divmod(1_700_000_000_000_000_000 + i * period_ns, 1_000_000_000))
        imu = t["sensor_msgs/msg/Imu"](
            t["std_msgs/msg/Header"](stamp, "floor_imu"), t["geometry_msgs/msg/Quaternion"](0.0, 0.0, 0.0, 1.0),
            np.zeros(9), t["geometry_msgs/msg/Vector3"](i / 1000.0, 0.0, 0.0), np.zeros(9),
            t["geometry_msgs/msg/Vector3"](0.0, 0.0, 9.81 + (i % 1000) / 100.0), np.zeros(9))
        msg = t["vendor_msgs/msg/ImuStamped"](t["std_msgs/msg/Header"](stamp, "vendor_frame"), 21.5, imu)
        msgtype = "vendor_msgs/msg/ImuStamped"
        if two_deep:
            msg = t["vendor_msgs/msg/Outer"](t["std_msgs/msg/Header"](stamp, "outer"), 3.5, msg)
            msgtype = "vendor_msgs/msg/Outer"
        out.append((T0_NS + i * period_ns, bytes(store.serialize_cdr(msg, msgtype))))
    return out


def _write_vendor_bag(
    path: Path, storage: str, *, two_deep: bool = False, n: int = N_NESTED, period_ns: int = 10_000_000
) -> Path:
    store = _vendor_store()
    msgtype = "vendor_msgs/msg/Outer" if two_deep else "vendor_msgs/msg/ImuStamped"
    messages = _vendor_messages(store, two_deep=two_deep, n=n, period_ns=period_ns)
    if storage == "ros1":
        out = path.with_suffix(".bag")
        bags.write_ros1_bag(out, {"/vendor/imu": msgtype, "/status": STRING},
                            [("/vendor/imu", t, raw) for t, raw in messages] + [("/status", T0_NS, _string_raw("up"))],
                            extra_types={"vendor_msgs/msg/ImuStamped": VENDOR_IMU, "vendor_msgs/msg/Outer": VENDOR_OUTER})
        return out
    with bags.write_bag(path, storage=storage) as sink:  # type: ignore[arg-type]
        sink.add_topic("/vendor/imu", msgtype, typestore=store)
        sink.add_topic("/status", STRING)
        for t, raw in messages:
            sink.write_raw("/vendor/imu", t, raw)
        sink.write_raw("/status", T0_NS, _string_raw("up"))
    return path


@pytest.mark.parametrize("two_deep", [False, True], ids=["one-deep", "two-deep"])
@pytest.mark.parametrize("storage", ["mcap", "sqlite3", "ros1"])
def test_an_imu_nested_in_a_vendor_message_is_read_by_message_path_with_the_bags_own_types(
    tmp_path: Path, storage: str, two_deep: bool
) -> None:
    bag = _write_vendor_bag(tmp_path / "vendor", storage, two_deep=two_deep)
    path = "/vendor/imu.data.imu" if two_deep else "/vendor/imu.imu"
    assert "vendor_msgs/msg/ImuStamped" not in cdr.jazzy_typestore().fielddefs  # nothing installed
    with bags.open_bag(bag) as source:
        assert bags.find_imu_topic(source) == path  # no plain Imu topic: the one nested Imu is found
        named = bags.read_imu(source, path)
        found = bags.read_imu(source)
    for read in (named, found):
        assert read.topic == path
        assert read.n_read == N_NESTED and read.n_rejected == 0
        i = np.arange(N_NESTED)
        assert_array_equal(read.imu.stamp_ns, T0_NS + i * 10_000_000)
        assert_array_equal(read.imu.linear_acceleration, np.column_stack([0 * i, 0 * i, 9.81 + i / 100.0]))
        assert_array_equal(read.imu.angular_velocity[:, 0], i / 1000.0)
        assert_array_equal(read.imu.orientation, np.tile([0.0, 0.0, 0.0, 1.0], (N_NESTED, 1)))
        assert read.imu.frame_id == "floor_imu"  # the inner header, not the wrapper's


@pytest.mark.parametrize(
    ("path", "fragment"),
    [
        ("/vendor/imu", "carries vendor_msgs/msg/ImuStamped, not sensor_msgs/msg/Imu; the Imu inside it is at /vendor/imu.imu"),
        ("/vendor/imu.header", "is a std_msgs/msg/Header, not a sensor_msgs/msg/Imu"),
        ("/vendor/imu.imux", "has no field 'imux'; its fields: header, temperature, imu"),
        ("/vendor/imu.temperature", "is not a message field"),
        ("/vendor/imu.", "is not a message path"),
        ("/nowhere.imu", "has no topic /nowhere"),
    ],
)
def test_a_wrong_message_path_is_refused_with_what_is_there(tmp_path: Path, path: str, fragment: str) -> None:
    bag = _write_vendor_bag(tmp_path / "vendor", "mcap")
    with bags.open_bag(bag) as source, pytest.raises(BagError) as err:
        bags.read_imu(source, path)
    assert fragment in str(err.value)
    assert "\n" not in str(err.value)


def test_several_nested_imus_and_no_plain_one_must_be_named(tmp_path: Path) -> None:
    store = _vendor_store()
    messages = _vendor_messages(store, two_deep=False)
    with bags.write_bag(tmp_path / "two", storage="mcap") as sink:
        for topic in ("/left/imu", "/right/imu"):
            sink.add_topic(topic, "vendor_msgs/msg/ImuStamped", typestore=store)
            sink.write_raw(topic, messages[0][0], messages[0][1])
    with bags.open_bag(tmp_path / "two") as source:
        with pytest.raises(BagError, match=r"several nested ones \(/left/imu\.imu, /right/imu\.imu\); name one"):
            bags.find_imu_topic(source)
        assert bags.read_imu(source, "/right/imu.imu").n_accepted == 1


def test_a_broken_wrapper_message_is_counted_with_its_reason(tmp_path: Path) -> None:
    store = _vendor_store()
    messages = _vendor_messages(store, two_deep=False)
    messages[3] = (messages[3][0], messages[3][1][:40])  # cut short inside the nested Imu
    with bags.write_bag(tmp_path / "cut", storage="sqlite3") as sink:
        sink.add_topic("/vendor/imu", "vendor_msgs/msg/ImuStamped", typestore=store)
        for t, raw in messages:
            sink.write_raw("/vendor/imu", t, raw)
    with bags.open_bag(tmp_path / "cut") as source:
        read = bags.read_imu(source, "/vendor/imu.imu")
    assert read.n_read == N_NESTED and read.n_accepted == N_NESTED - 1
    assert [r.index for r in read.rejected] == [3]
    assert read.rejected[0].reason.startswith("cannot decode vendor_msgs/msg/ImuStamped")


# --- the real robot recordings (test/data/real/PROVENANCE.md) -----------------------------------

REAL = Path(__file__).resolve().parent / "data" / "real"


@pytest.mark.parametrize(
    ("name", "topics", "imu_count", "rate_hz", "frame", "up_axis"),
    [
        ("test1.bag", {"/imu/data": 11865, "/husky_velocity_controller/odom": 3952, "/fix": 989}, 11865, 30.0, "imu_link", 1),
        ("test2.bag", {"/imu/data": 3061, "/jackal_velocity_controller/odom": 3060}, 3061, 50.0, "base_link", 2),
    ],
)
def test_the_real_ros1_bags_read_as_their_provenance_says(
    name: str, topics: dict[str, int], imu_count: int, rate_hz: float, frame: str, up_axis: int
) -> None:
    with bags.open_bag(REAL / name) as source:
        assert source.storage == "rosbag1"
        assert source.topic_message_counts() == topics
        assert bags.find_imu_topic(source) == "/imu/data"
        read = bags.read_imu(source)
        odom = next(t for t in topics if t.endswith("/odom"))
        n_odom = sum(1 for _ in bags.iter_raw(source, [odom]))
    assert read.n_read == read.n_accepted == imu_count and n_odom == topics[odom]
    steps_s = np.diff(read.imu.stamp_ns) * 1e-9
    assert abs(1.0 / np.median(steps_s) - rate_hz) < 0.1  # PROVENANCE: ~30 Hz and ~50 Hz
    assert read.imu.frame_id == frame
    # Gravity (specific force, +g up) on +y for the Husky's IMU on its side, on +z for the Jackal.
    mean = read.imu.linear_acceleration.mean(axis=0)
    assert abs(mean[up_axis] - 9.8) < 0.2 and np.all(np.abs(np.delete(mean, up_axis)) < 0.5)


def test_offline_replay_of_a_nested_imu_names_it_in_the_summary(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    bag = _write_vendor_bag(tmp_path / "vendor", "ros1", two_deep=True, n=2500, period_ns=2_500_000)  # 400 Hz
    for k, extra in enumerate([[], ["--topic", "/vendor/imu.data.imu"]]):
        out = tmp_path / f"out{k}"
        run = subprocess.run([sys.executable, "-m", "npts_roll.cli.main", "replay", str(bag), "--offline", "--no-plot",
                              "--out", str(out), *extra], capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr
        summary = json.loads((out / "summary.json").read_text())
        assert summary["topic"] == "/vendor/imu.data.imu"
        assert summary["messages_read"] == summary["answered"] == 2500
