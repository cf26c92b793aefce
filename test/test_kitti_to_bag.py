"""kitti_to_bag: KITTI sequences to rosbag2 (MCAP, sqlite3) and back through the bag source, with
every point, stamp, label and pose kept; frame ranges, --force, and failures that name the file
and leave nothing behind."""

from __future__ import annotations

import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from pcpnet_ros.bags import BagError, messages
from pcpnet_ros.cli import kitti_to_bag as cli
from pcpnet_ros.kitti_to_bag import CLOUD_TOPIC, ODOMETRY_TOPIC, TF_TOPIC, kitti_to_bag, qos
from pcpnet_ros.sim.writer import CALIBRATION_TR, camera_poses
from pcpnet_ros.sources.bag import BagSource
from pcpnet_ros.sources.kitti import KittiSequence

BASE_EPOCH = "1317000000.123456789"
BASE_EPOCH_NS = 1_317_000_000_123_456_789
STORAGES = ["mcap", "sqlite3"]


def _lidar_poses(count: int) -> np.ndarray:
    """A smooth drive: yaw turning, moving forward and slightly up (exactly orthonormal)."""
    poses = np.tile(np.eye(4), (count, 1, 1))
    for index in range(count):
        yaw, pitch = 0.05 * index, 0.002 * index
        cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
        poses[index, :3, :3] = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]]) @ np.array(
            [[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]]
        )
        poses[index, :3, 3] = (1.1 * index, 0.3 * index**1.5, 0.01 * index)
    return poses


def write_labelled_copy(sample: Path, folder: Path) -> Path:
    """`folder/sequences/91`: the sample's scans plus labels, irregular times.txt, calib.txt and
    poses.txt written here, as SemanticKITTI has them."""
    sequence = folder / "sequences" / "91"
    shutil.copytree(sample / "velodyne", sequence / "velodyne")
    (sequence / "labels").mkdir()
    scans = sorted((sequence / "velodyne").glob("*.bin"))
    rng = np.random.default_rng(7)
    for scan in scans:
        points = scan.stat().st_size // 16
        instance = rng.integers(0, 40, points, dtype=np.uint32) << 16
        labels = instance | rng.choice(np.array([10, 40, 50, 70, 252], np.uint32), points)
        labels.astype("<u4").tofile(sequence / "labels" / f"{scan.stem}.label")
    times = 0.1036 * np.arange(len(scans)) + rng.uniform(0, 0.002, len(scans))
    (sequence / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    tr = " ".join(f"{v:.17g}" for v in CALIBRATION_TR[:3].ravel())
    (sequence / "calib.txt").write_text(f"P0: {' '.join(['0'] * 12)}\nTr: {tr}\n")
    cameras = camera_poses(_lidar_poses(len(scans)))[:, :3, :4].reshape(len(scans), 12)
    text = "".join(" ".join(f"{v:.17g}" for v in row) + "\n" for row in cameras)
    (sequence / "poses.txt").write_text(text)
    return sequence


@pytest.fixture(scope="module")
def labelled(kitti_sample_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_labelled_copy(kitti_sample_dir, tmp_path_factory.mktemp("kitti"))


def _assert_same_scans(bag: BagSource, kitti: KittiSequence, first: int, base_ns: int) -> None:
    """The bag holds kitti's scans from `first` on, every value equal (poses to rounding, since
    they travel as quaternions), stamps shifted by `base_ns`."""
    origin = None if kitti.poses is None else np.linalg.inv(kitti.poses[first])
    for index, from_bag in enumerate(bag):
        expected = kitti.scan(first + index)
        assert from_bag.stamp_ns == base_ns + expected.stamp_ns
        assert from_bag.frame_id == "velo_link"
        assert from_bag.points.dtype == np.float32
        np.testing.assert_array_equal(from_bag.points, expected.points)
        if expected.labels is None:
            assert from_bag.labels is None
        else:
            assert from_bag.labels is not None and from_bag.labels.dtype == np.uint32
            np.testing.assert_array_equal(from_bag.labels, expected.labels)
        if origin is None or expected.pose is None:
            assert from_bag.pose is None
        else:
            assert from_bag.pose is not None
            np.testing.assert_allclose(from_bag.pose, origin @ expected.pose, atol=1e-9)


@pytest.mark.parametrize("storage", STORAGES)
def test_real_sample_round_trip(kitti_sample_dir: Path, tmp_path: Path, storage: str) -> None:
    summary = kitti_to_bag(kitti_sample_dir, tmp_path / "bag", storage=storage)
    assert (summary.scans, summary.points) == (10, 1_235_429)
    assert summary.size > 16 * summary.points  # x, y, z, intensity per point at least
    kitti = KittiSequence(kitti_sample_dir, frame_id="velo_link")
    with BagSource(tmp_path / "bag") as bag:
        assert len(bag) == 10 and bag.topic == CLOUD_TOPIC and bag.odometry_topic is None
        np.testing.assert_array_equal(bag.stamps_ns, np.arange(10) * 100_000_000)
        _assert_same_scans(bag, kitti, 0, 0)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]


@pytest.mark.parametrize("storage", STORAGES)
def test_labelled_round_trip_through_the_cli(
    labelled: Path, tmp_path: Path, storage: str, capsys: pytest.CaptureFixture[str]
) -> None:
    output = tmp_path / "bag"
    argv = [str(labelled), str(output), "--storage", storage, "--base-epoch", BASE_EPOCH]
    assert cli.main(argv) == 0
    assert "wrote 10 scans" in capsys.readouterr().out
    kitti = KittiSequence(labelled, frame_id="velo_link")
    assert kitti.poses is not None
    with BagSource(output) as bag:
        assert bag.odometry_topic == ODOMETRY_TOPIC
        _assert_same_scans(bag, kitti, 0, BASE_EPOCH_NS)
        np.testing.assert_allclose(bag.poses[4], _lidar_poses(10)[4], atol=1e-9)
    with AnyReader([output], default_typestore=messages.TYPESTORE) as reader:
        depths = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
        assert depths == {CLOUD_TOPIC: [qos(10)], ODOMETRY_TOPIC: [qos(10)], TF_TOPIC: [qos(100)]}
        assert {c.topic: c.msgcount for c in reader.connections} == dict.fromkeys(depths, 10)
        for connection, log_ns, raw in reader.messages():
            message = reader.deserialize(raw, connection.msgtype)
            header = (
                message.transforms[0].header if connection.topic == TF_TOPIC else message.header
            )
            assert messages.stamp_ns(header) == log_ns
            if connection.topic == TF_TOPIC:
                transform = message.transforms[0]
                assert (transform.header.frame_id, transform.child_frame_id) == (
                    "odom",
                    "velo_link",
                )
            if connection.topic == ODOMETRY_TOPIC:
                assert (header.frame_id, message.child_frame_id) == ("odom", "velo_link")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]


def test_frames_select_a_range(labelled: Path, tmp_path: Path) -> None:
    assert cli.main([str(labelled), str(tmp_path / "bag"), "--frames", "3:7"]) == 0
    kitti = KittiSequence(labelled, frame_id="velo_link")
    with BagSource(tmp_path / "bag") as bag:
        assert len(bag) == 4
        _assert_same_scans(bag, kitti, 3, 0)
        np.testing.assert_array_equal(bag.poses[0], np.eye(4))
    summary = kitti_to_bag(labelled, tmp_path / "tail", frames=slice(8, None))
    assert summary.scans == 2


def test_force_replaces_and_nothing_is_overwritten_without_it(
    kitti_sample_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    output = tmp_path / "bag"
    assert cli.main([str(kitti_sample_dir), str(output), "--frames", ":2"]) == 0
    capsys.readouterr()
    assert cli.main([str(kitti_sample_dir), str(output), "--frames", "5:"]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and str(output) in error and "--force" in error
    with BagSource(output) as bag:
        assert len(bag) == 2
    assert cli.main([str(kitti_sample_dir), str(output), "--frames", "5:", "--force"]) == 0
    with BagSource(output) as bag:
        assert len(bag) == 5 and bag[0].stamp_ns == 500_000_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bag"]
    assert sorted(p.name for p in output.iterdir()) == ["bag.mcap", "metadata.yaml"]


def _truncate_scan(sequence: Path) -> Path:
    path = sequence / "velodyne" / "000004.bin"
    with path.open("ab") as file:
        file.write(b"\0\0\0")
    return path


def _drop_a_label(sequence: Path) -> Path:
    path = sequence / "labels" / "000007.label"
    path.write_bytes(path.read_bytes()[:-4])
    return path


def _replace(name: str, text: str) -> Callable[[Path], Path]:
    def damage(sequence: Path) -> Path:
        (sequence / name).write_text(text)
        return sequence / name

    return damage


def _remove_scans(sequence: Path) -> Path:
    for path in (sequence / "velodyne").glob("*.bin"):
        path.unlink()
    return sequence / "velodyne"


def _remove_calib(sequence: Path) -> Path:
    (sequence / "calib.txt").unlink()
    return sequence / "calib.txt"


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (_truncate_scan, "not a multiple of 16"),
        (_drop_a_label, "labels x 4 bytes"),
        (_replace("times.txt", "0.0\nzero point one\n"), "not a table of numbers"),
        (_replace("times.txt", "0.0\n0.1\n"), "2 times for 10 scans"),
        (_replace("poses.txt", "1 0 0 0 0 1 0 0 0 0 1\n" * 10), "expected 12 numbers"),
        (_replace("calib.txt", "P0: 1 2 3\nTr: x y\n"), "line 2"),
        (_replace("calib.txt", "P0: 1 0 0 0 0 1 0 0 0 0 1 0\n"), "no Tr line"),
        (_remove_calib, "missing"),
        (_remove_scans, "no .bin scans"),
    ],
)
def test_failures_name_the_file_and_leave_nothing(
    labelled: Path,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    damage: Callable[[Path], Path],
    message: str,
) -> None:
    sequence = tmp_path / "in" / "sequences" / "91"
    shutil.copytree(labelled, sequence)
    culprit = damage(sequence)
    out = tmp_path / "out"
    out.mkdir()
    assert cli.main([str(sequence), str(out / "bag")]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and error.startswith("kitti_to_bag: error: "), error
    assert str(culprit) in error and message in error, error
    assert list(out.iterdir()) == []


def test_missing_sequence_and_bad_arguments(
    tmp_path: Path, kitti_sample_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main([str(tmp_path / "nowhere"), str(tmp_path / "bag")]) == 2
    assert str(tmp_path / "nowhere" / "velodyne") in capsys.readouterr().err
    assert cli.main([str(kitti_sample_dir), str(tmp_path / "missing" / "bag")]) == 2
    assert str(tmp_path / "missing") in capsys.readouterr().err
    assert cli.main([str(kitti_sample_dir), str(tmp_path / "bag"), "--frames", "20:30"]) == 2
    assert "selects none of its 10 scans" in capsys.readouterr().err
    for argv in (["--frames", "3"], ["--base-epoch", "1.0000000001"], ["--storage", "zip"]):
        with pytest.raises(SystemExit) as exit_info:
            cli.main([str(kitti_sample_dir), str(tmp_path / "bag"), *argv])
        assert exit_info.value.code == 2
    capsys.readouterr()
    with pytest.raises(BagError, match="do not fit"):
        kitti_to_bag(kitti_sample_dir, tmp_path / "bag", base_epoch_ns=2**31 * 10**9)
    assert list(tmp_path.iterdir()) == []


def test_runs_as_a_module(kitti_sample_dir: Path, tmp_path: Path) -> None:
    command = [
        sys.executable,
        "-m",
        "pcpnet_ros.cli.kitti_to_bag",
        str(kitti_sample_dir),
        str(tmp_path / "b"),
    ]
    result = subprocess.run(
        [*command, "--frames", "0:2", "--storage", "sqlite3"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert "wrote 2 scans" in result.stdout
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["b.db3", "metadata.yaml"]
