"""The fast bag paths (rosbags internals) against rosbags' public API, on real and written bags.

``NPTS_ROLL_BAG_FAST_PATHS=0`` forces the public-API fallback that any rosbags release other
than the tested one gets; each test reads or writes the same bag both ways and compares.
"""

from __future__ import annotations

from importlib.metadata import version
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
from numpy.testing import assert_array_equal

from npts_roll.io import bags, cdr, fast_paths
from npts_roll.io.mcap_read import read_topic_mcap

if TYPE_CHECKING:
    from npts_roll.io.bag_write import CompressionName, StorageName

ROOT = Path(__file__).resolve().parents[1]
ARTERIAL = ROOT / "bags" / "arterial_small"
REAL = ROOT / "test" / "data" / "real"
IMU = "sensor_msgs/msg/Imu"
ACCEL = "geometry_msgs/msg/AccelStamped"
JOINTS = "sensor_msgs/msg/JointState"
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


@pytest.fixture
def public_api(monkeypatch: pytest.MonkeyPatch) -> None:
    """rosbags' public API only, as on any release other than the tested one."""
    monkeypatch.setenv(fast_paths.FAST_PATHS_ENV, "0")


Raw = list[tuple[str, int, bytes]]


def _read_both(path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[bags.ImuRead, bags.ImuRead, Raw, Raw]:
    """read_imu and iter_raw of ``path`` with the fast paths, then with the public API only."""
    got = []
    for env in ("1", "0"):
        monkeypatch.setenv(fast_paths.FAST_PATHS_ENV, env)
        with bags.open_bag(path) as source:
            read = bags.read_imu(source)
            raws = [(m.topic, m.log_time_ns, bytes(m.rawdata)) for m in bags.iter_raw(source)]
        got.append((read, raws))
    (fast, fast_raws), (public, public_raws) = got
    return fast, public, fast_raws, public_raws


def _assert_same_read(a: bags.ImuRead, b: bags.ImuRead) -> None:
    for name in FIELDS:
        assert_array_equal(getattr(a.imu, name), getattr(b.imu, name), err_msg=name)
    assert a.imu.frame_id == b.imu.frame_id
    assert_array_equal(a.log_time_ns, b.log_time_ns)
    assert (a.topic, a.n_read, a.rejected) == (b.topic, b.n_read, b.rejected)


def test_the_rule_is_the_exact_tested_release_and_the_switch() -> None:
    assert fast_paths.rosbags_version() == version("rosbags")
    assert fast_paths.fast_paths_allowed("0.11.9", None)
    assert fast_paths.fast_paths_allowed("0.11.9", "1")
    assert not fast_paths.fast_paths_allowed("0.11.9", "0")
    assert not fast_paths.fast_paths_allowed("0.11.9", " 0 ")
    for other in ("0.11.10", "0.12.0", "0.11.8", "unknown", "0.11.9.post1"):
        assert not fast_paths.fast_paths_allowed(other, None), other


def test_the_installed_rosbags_has_the_internals_the_fast_paths_use() -> None:
    """Fails when rosbags is upgraded (the pin in constraints.txt) and an internal moved: then
    either update ROSBAGS_FAST_PATH_VERSION with the fast paths, or leave them to the fallback."""
    if version("rosbags") != fast_paths.ROSBAGS_FAST_PATH_VERSION:
        pytest.skip("another rosbags release: the fast paths are off, the fallback is what runs")
    import dataclasses

    from rosbags.rosbag2 import Writer
    from rosbags.rosbag2.reader import DirectoryReader
    from rosbags.rosbag2.storage_mcap import McapReader, McapWriter, PendingChunk, decompress
    from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

    assert callable(decompress) and isinstance(DirectoryReader, type)
    assert [f.name for f in dataclasses.fields(PendingChunk)] == ["message_start_time", "message_end_time", "bio", "msgs"]
    assert callable(McapWriter.close_chunk) and callable(McapWriter.write)
    assert "STORAGE_PLUGINS" in vars(Writer) and callable(Sqlite3Writer.write)
    with bags.open_bag(ARTERIAL) as source:
        storage = source._r2.storage if source._r2 is not None else None
        assert isinstance(storage, DirectoryReader)
        st = storage.storages[0]
        assert isinstance(st, McapReader) and st.bio is not None
        c = st.chunks[0]
        for name in ("chunk_start_offset", "uncompressed_size", "compressed_size", "compression",
                     "message_index_offsets", "channel_count"):
            assert hasattr(c, name), name


def test_the_switch_really_turns_the_mcap_scanner_off(monkeypatch: pytest.MonkeyPatch) -> None:
    with bags.open_bag(ARTERIAL) as source:
        topic = bags.find_imu_topic(source)
        fast = read_topic_mcap(source, topic)
        monkeypatch.setenv(fast_paths.FAST_PATHS_ENV, "0")
        assert read_topic_mcap(source, topic) is None
    assert fast is not None and fast[1].shape[0] == 30_000  # bags/README.md: 60 s at 500 Hz


@pytest.mark.parametrize(
    ("path", "n_imu"),
    # bags/README.md (60 s at 500 Hz) and test/data/real/PROVENANCE.md (the /imu/data counts).
    [(ARTERIAL, 30_000), (REAL / "test1.bag", 11_865), (REAL / "test2.bag", 3_061)],
    ids=lambda p: getattr(p, "name", str(p)),
)
def test_real_bags_read_the_same_both_ways(path: Path, n_imu: int, monkeypatch: pytest.MonkeyPatch) -> None:
    fast, public, fast_raws, public_raws = _read_both(path, monkeypatch)
    _assert_same_read(fast, public)
    assert fast.n_read == fast.n_accepted == n_imu
    assert fast_raws == public_raws


def _imu(n: int, seed: int, frame: str = "floor_imu") -> cdr.ImuBatch:
    rng = np.random.default_rng(seed)
    return cdr.ImuBatch(
        stamp_ns=T0_NS + np.arange(n, dtype=np.int64) * 1_000_000,
        orientation=rng.normal(size=(n, 4)),
        orientation_cov=rng.normal(size=(n, 9)),
        angular_velocity=rng.normal(size=(n, 3)),
        angular_velocity_cov=rng.normal(size=(n, 9)),
        linear_acceleration=rng.normal(size=(n, 3)),
        linear_acceleration_cov=rng.normal(size=(n, 9)),
        frame_id=frame,
    )


def _write(path: Path, batch: cdr.ImuBatch, *, packed: bool, **options: object) -> dict[str, bytes]:
    """An Imu topic (batch), an AccelStamped and a JointState topic, plus single messages."""
    n = len(batch)
    rng = np.random.default_rng(9)
    lin, ang = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    imu = cdr.pack_imu(batch) if packed else cdr.encode_imu_batch(batch)
    accel = cdr.pack_accel_stamped(batch.stamp_ns, "npts", lin, ang) if packed else cdr.encode_accel_stamped_batch(
        batch.stamp_ns, "npts", lin, ang)
    encode_joints = cdr.pack_joint_state if packed else cdr.encode_joint_state_batch
    joints = encode_joints(batch.stamp_ns, "npts", ["q1", "q2", "q3"], lin, ang)
    with bags.write_bag(path, **options) as sink:  # type: ignore[arg-type]
        for topic, msgtype in (("/floor/imu", IMU), ("/npts/accel", ACCEL), ("/npts/state", JOINTS)):
            sink.add_topic(topic, msgtype)
        first = cdr.encode_accel_stamped_batch(np.array([T0_NS - 5]), "first", lin[:1], ang[:1])[0]
        sink.write_raw("/npts/accel", T0_NS - 5, first)  # a single write before the batches
        sink.write_raw_batch("/floor/imu", batch.stamp_ns + 250_000, imu)
        sink.write_raw_batch("/npts/accel", batch.stamp_ns, accel)
        sink.write_raw_batch("/npts/state", batch.stamp_ns, joints)
    return {p.name: p.read_bytes() for p in sorted(path.iterdir())}


@pytest.mark.parametrize(
    ("storage", "compression", "max_file_size_bytes"),
    [("mcap", "none", None), ("mcap", "chunk", None), ("mcap", "none", 900_000), ("mcap", "file", None),
     ("mcap", "message", None), ("sqlite3", "none", None), ("sqlite3", "none", 900_000)],
)
def test_written_bags_are_the_same_files_both_ways(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, storage: StorageName, compression: CompressionName,
    max_file_size_bytes: int | None,
) -> None:
    batch = _imu(6000, seed=3)  # about 3.5 MB across the three topics: several 1 MiB chunks
    files = {}
    for env, packed in (("1", True), ("1", False), ("0", True), ("0", False)):
        monkeypatch.setenv(fast_paths.FAST_PATHS_ENV, env)
        files[env, packed] = _write(tmp_path / f"{env}{packed}" / "bag", batch, packed=packed, storage=storage,
                                    compression=compression, max_file_size_bytes=max_file_size_bytes)
    reference = files["0", False]  # rosbags' public Writer.write, one bytes object per message
    # About 4 MB of records (6000 x 371 + 6001 x 123 + 6000 x 167 bytes with overhead): one file,
    # or five of 0.9 MB.
    assert len(reference) - 1 == (1 if max_file_size_bytes is None else 5)
    for key, got in files.items():
        assert got == reference, key
    with bags.open_bag(tmp_path / "1True" / "bag") as source:
        assert source.topic_message_counts() == {"/floor/imu": 6000, "/npts/accel": 6001, "/npts/state": 6000}
    fast, public, fast_raws, public_raws = _read_both(tmp_path / "1True" / "bag", monkeypatch)
    _assert_same_read(fast, public)
    for name in FIELDS:
        assert_array_equal(getattr(fast.imu, name), getattr(batch, name), err_msg=name)
    assert fast_raws == public_raws
    times = [t for _, t, _ in fast_raws]
    assert len(times) == 18_001 and times == sorted(times)  # log-time order across topics and files


def test_the_fallback_writer_is_rosbags_own(tmp_path: Path, public_api: None) -> None:
    from rosbags.rosbag2 import Writer

    with bags.write_bag(tmp_path / "bag") as sink:
        assert type(sink._pieces[0].writer) is Writer


@pytest.mark.parametrize("path", [ARTERIAL, REAL / "test2.bag"], ids=lambda p: p.name)
def test_a_real_recording_rewritten_gives_the_same_bag_both_ways(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, path: Path
) -> None:
    with bags.open_bag(path) as source:
        read = bags.read_imu(source)
    raws = cdr.pack_imu(read.imu)
    files = {}
    for env in ("1", "0"):
        monkeypatch.setenv(fast_paths.FAST_PATHS_ENV, env)
        out = tmp_path / env / "bag"
        with bags.write_bag(out, compression="chunk") as sink:
            sink.add_topic("/floor/imu", IMU)
            sink.write_raw_batch("/floor/imu", read.log_time_ns, raws)
        files[env] = {p.name: p.read_bytes() for p in out.iterdir()}
        with bags.open_bag(out) as again:
            back = bags.read_imu(again)
        for name in FIELDS:
            assert_array_equal(getattr(back.imu, name), getattr(read.imu, name), err_msg=name)
        assert_array_equal(back.log_time_ns, read.log_time_ns)
        assert back.imu.frame_id == read.imu.frame_id
    assert files["1"] == files["0"]
