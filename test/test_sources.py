"""Scan sources behind one interface: open_source picks each kind, the simulated source, the bag
source's topic choice, field decoding and pose matching, and the readers built on sources."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from pcpnet_ros import pointcloud2
from pcpnet_ros.bags import BagError, messages
from pcpnet_ros.benchmarks.core import read_points
from pcpnet_ros.evaluation import realism
from pcpnet_ros.kitti_to_bag import kitti_to_bag
from pcpnet_ros.sim.simulator import SequenceSimulator, SimulationConfig, write_dataset
from pcpnet_ros.sources import ScanSource, SourceError, open_source
from pcpnet_ros.sources.bag import BagSource
from pcpnet_ros.sources.kitti import KittiError, KittiSequence
from pcpnet_ros.sources.simulated import SimulatedSource

CLOUD_TYPE = messages.TYPESTORE.types[messages.CLOUD]
FIELD_TYPE = messages.TYPESTORE.types["sensor_msgs/msg/PointField"]


@pytest.fixture(scope="module")
def bags(kitti_sample_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The sample's first three scans as an MCAP and a sqlite3 bag."""
    folder = tmp_path_factory.mktemp("bags")
    for storage in ("mcap", "sqlite3"):
        kitti_to_bag(kitti_sample_dir, folder / storage, storage=storage, frames=slice(0, 3))
    return {"mcap": folder / "mcap", "sqlite3": folder / "sqlite3"}


def test_open_source_picks_each_kind(kitti_sample_dir: Path, bags: dict[str, Path]) -> None:
    kinds = {
        bags["mcap"]: (BagSource, 3),
        bags["mcap"] / "mcap.mcap": (BagSource, 3),
        bags["sqlite3"]: (BagSource, 3),
        bags["sqlite3"] / "sqlite3.db3": (BagSource, 3),
        kitti_sample_dir: (KittiSequence, 10),
        kitti_sample_dir.parent.parent: (KittiSequence, 10),
        str(kitti_sample_dir): (KittiSequence, 10),
        "sim:seed=1,scans=2,sequence=3": (SimulatedSource, 2),
        "sim": (SimulatedSource, 60),
    }
    for spec, (kind, length) in kinds.items():
        with open_source(spec) as source:
            assert isinstance(source, kind) and isinstance(source, ScanSource), spec
            assert len(source) == length, spec
    with (
        open_source(bags["sqlite3"] / "sqlite3.db3") as bag,
        open_source(kitti_sample_dir) as kitti,
    ):
        scan, expected = bag[2], kitti[2]
        assert scan.stamp_ns == expected.stamp_ns == 200_000_000
        np.testing.assert_array_equal(scan.points, expected.points)


def test_open_source_says_what_it_accepts(tmp_path: Path) -> None:
    for name in ("00", "01"):
        velodyne = tmp_path / "root" / "sequences" / name / "velodyne"
        velodyne.mkdir(parents=True)
        np.zeros((2, 4), np.float32).tofile(velodyne / "000000.bin")
    with pytest.raises(SourceError, match=r"holds sequences \['00', '01'\]"):
        open_source(tmp_path / "root")
    (tmp_path / "notes.txt").write_text("no scans")
    for spec in (tmp_path / "nowhere", tmp_path / "notes.txt", tmp_path, "simulate"):
        with pytest.raises(SourceError, match="expected a rosbag2 bag") as error:
            open_source(spec)
        assert str(spec) in str(error.value)
    for spec in ("sim:seed=x", "sim:speed=3", "sim:scans=0", "sim:seed"):
        with pytest.raises(SourceError, match="simulated drive"):
            open_source(spec)
    (tmp_path / "broken.mcap").write_bytes(b"\x89MCAP0\r\n not really")
    with pytest.raises(BagError, match=r"broken\.mcap"):
        open_source(tmp_path / "broken.mcap")
    # a bag's fault is a source's fault: callers of open_source catch one error for every kind
    with pytest.raises(SourceError, match=r"broken\.mcap"):
        open_source(tmp_path / "broken.mcap")


def test_the_interface_on_kitti(kitti_sample_dir: Path) -> None:
    source = KittiSequence(kitti_sample_dir)
    assert len(source) == 10 and str(source) == str(kitti_sample_dir)
    scans = list(source)
    assert [s.stamp_ns for s in scans] == [i * 100_000_000 for i in range(10)]
    assert scans[3].stamp == pytest.approx(0.3)
    np.testing.assert_array_equal(source[-1].points, scans[9].points)
    assert source[0].xyz.shape == (124_668, 3) and source[0].points.dtype == np.float32
    assert all(s.labels is None and s.pose is None and s.frame_id == "velodyne" for s in scans)
    for index in (10, -11):
        with pytest.raises(IndexError, match="10 scans"):
            source.scan(index)


def test_simulated_source_matches_the_written_drive(tmp_path: Path) -> None:
    """Labels and poses on every scan; the same scans as `simulate` writes and KittiSequence reads
    back (poses to the written text's precision)."""
    simulated = SimulatedSource(seed=3, scans=3, sequence=1)
    write_dataset(tmp_path, 1, 3, seed=3, first_sequence=1)
    written = KittiSequence(tmp_path, "01")
    simulator = SequenceSimulator(SimulationConfig(), 3, 1, 3)
    for index, (scan, expected) in enumerate(zip(simulated, written, strict=True)):
        assert scan.stamp_ns == expected.stamp_ns == index * 100_000_000
        assert scan.labels is not None and scan.labels.dtype == np.uint32
        assert len(scan.labels) == len(scan.points) > 50_000
        np.testing.assert_array_equal(scan.points, expected.points)
        np.testing.assert_array_equal(scan.labels, expected.labels)
        np.testing.assert_array_equal(scan.points, simulator.scan(index).points)
        assert scan.pose is not None and expected.pose is not None
        np.testing.assert_allclose(scan.pose, expected.pose, atol=1e-6)
    np.testing.assert_array_equal(simulated[0].pose, np.eye(4))
    assert np.linalg.norm(simulated[2].pose[:3, 3]) > 0.5  # the car moves


def _cloud(stamp: int, frame: str, points: int, fields: dict[str, np.ndarray]) -> bytes:
    xyz = np.arange(points * 3, dtype=np.float32).reshape(points, 3) + stamp % 1000
    message = pointcloud2.encode(xyz, messages.header(stamp, frame), CLOUD_TYPE, FIELD_TYPE, fields)
    return bytes(messages.TYPESTORE.serialize_cdr(message, messages.CLOUD))


def _pose(x: float) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, 3] = (x, 2.0, 0.5)
    pose[:2, :2] = [[np.cos(x), -np.sin(x)], [np.sin(x), np.cos(x)]]
    return pose


@pytest.fixture(scope="module")
def two_topics(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """/a: 4 clouds with uint16 intensity and labels, two logged at the same time; /b: 2 x, y, z
    clouds; /odom: poses of `lidar` near the /a stamps (one too far off), one of `base_link`."""
    path = tmp_path_factory.mktemp("custom") / "bag"
    store = messages.TYPESTORE
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        a = writer.add_connection("/a", messages.CLOUD, typestore=store)
        b = writer.add_connection("/b", messages.CLOUD, typestore=store)
        odom = writer.add_connection("/odom", messages.ODOMETRY, typestore=store)
        for number, (log, stamp) in enumerate([(10, 1_000), (20, 2_000), (20, 3_000), (30, 4_000)]):
            fields = {
                "intensity": np.full(5, number, np.uint16),
                "label": np.arange(5, dtype=np.uint32) + 100 * number,
            }
            writer.write(a, log * 10**6, _cloud(stamp * 10**6, "lidar", 5, fields))
        for log in (15, 25):
            writer.write(b, log * 10**6, _cloud(log * 10**6, "lidar", 3, {}))
        for stamp, frame, x in [
            (1_000_000_400, "lidar", 1.0),  # 0.4 ms after the first /a scan
            (2_000_000_000, "base_link", 5.0),  # another frame: ignored
            (2_999_999_900, "lidar", 3.0),
            (4_002_000_000, "lidar", 4.0),  # 2 ms off: too far
        ]:
            message = messages.odometry(stamp, "odom", frame, _pose(x))
            writer.write(odom, stamp, bytes(store.serialize_cdr(message, messages.ODOMETRY)))
    return path


def test_bag_source_names_the_candidate_topics(two_topics: Path) -> None:
    with pytest.raises(BagError, match=r"several .*PointCloud2 topics \['/a', '/b'\]; name one"):
        BagSource(two_topics)
    with pytest.raises(BagError, match=r"no .*PointCloud2 topic '/c' \(topics: \['/a', '/b'\]\)"):
        BagSource(two_topics, topic="/c")
    with pytest.raises(
        BagError, match=r"no nav_msgs/msg/Odometry topic '/gps' \(topics: \['/odom'\]\)"
    ):
        BagSource(two_topics, topic="/a", odometry_topic="/gps")


def test_bag_source_fields_stamps_and_poses(two_topics: Path) -> None:
    with BagSource(two_topics, topic="/a") as source:
        assert len(source) == 4 and source.odometry_topic == "/odom"
        scans = list(source)
        assert [s.stamp_ns for s in scans] == [n * 10**9 for n in (1, 2, 3, 4)]
        for number, scan in enumerate(scans):
            assert scan.points.shape == (5, 4) and scan.points.dtype == np.float32
            np.testing.assert_array_equal(scan.points[:, 3], number)
            assert scan.labels is not None and scan.labels.dtype == np.uint32
            np.testing.assert_array_equal(scan.labels, np.arange(5) + 100 * number)
        assert scans[1].pose is None and scans[3].pose is None
        assert scans[0].pose is not None and scans[2].pose is not None
        np.testing.assert_array_equal(scans[0].pose, np.eye(4))
        np.testing.assert_allclose(
            scans[2].pose, np.linalg.inv(_pose(1.0)) @ _pose(3.0), atol=1e-12
        )
        np.testing.assert_array_equal(source[2].points, scans[2].points)
    with BagSource(two_topics, topic="/b", pose_tolerance_ns=0) as source:
        assert [s.points.shape for s in source] == [(3, 3), (3, 3)]
        assert all(s.labels is None and s.pose is None for s in source)


def test_bag_without_clouds(tmp_path: Path) -> None:
    with Writer(tmp_path / "bag", version=9, storage_plugin=StoragePlugin.SQLITE3) as writer:
        writer.add_connection("/odom", messages.ODOMETRY, typestore=messages.TYPESTORE)
    with pytest.raises(BagError, match=r"bag: no sensor_msgs/msg/PointCloud2 topic"):
        BagSource(tmp_path / "bag")


def test_realism_and_benchmarks_read_through_sources(
    kitti_sample_dir: Path, bags: dict[str, Path]
) -> None:
    from_bag = realism.read_scans(bags["mcap"], limit=2)
    from_kitti = realism.read_scans(kitti_sample_dir.parent.parent, limit=2)
    assert len(from_bag) == len(from_kitti) == 2
    np.testing.assert_array_equal(from_bag[1], from_kitti[1])
    spread = realism.read_scans(kitti_sample_dir, limit=3, spread=True)
    np.testing.assert_array_equal(spread[1], KittiSequence(kitti_sample_dir)[3].points)
    description, points = read_points(None, 2)
    assert description.startswith("simulated drive") and len(points) == 2
    description, points = read_points(kitti_sample_dir, 20)
    assert description == str(kitti_sample_dir) and len(points) == 10
    with pytest.raises(KittiError):
        KittiSequence(kitti_sample_dir.parent)
