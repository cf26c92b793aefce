"""The drive simulator: KITTI layout, labels, pose/scan agreement, determinism and realism."""

from __future__ import annotations

import dataclasses
import filecmp
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

from pcpnet_ros import labels as semantic
from pcpnet_ros.cli import simulate
from pcpnet_ros.evaluation import realism
from pcpnet_ros.sim.primitives import Kind
from pcpnet_ros.sim.sensor import BEAMS, SensorConfig
from pcpnet_ros.sim.simulator import SequenceSimulator, SimulationConfig, write_dataset
from pcpnet_ros.sim.writer import CALIBRATION_TR, camera_poses
from pcpnet_ros.sources.kitti import KittiSequence

SCANS = 5
STATIC = SimulationConfig(sensor=SensorConfig(motion_distortion=False))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two short sequences written by the CLI (motion distortion on, the default)."""
    out = tmp_path_factory.mktemp("sim") / "kitti"
    argv = ["--out", str(out), "--sequences", "2", "--scans", str(SCANS), "--seed", "5"]
    assert simulate.main(argv) == 0
    return out


def _matrices(path: Path) -> np.ndarray:
    values = np.loadtxt(path, ndmin=2)
    matrices = np.tile(np.eye(4), (len(values), 1, 1))
    matrices[:, :3, :] = values.reshape(-1, 3, 4)
    return matrices


def test_layout(dataset: Path) -> None:
    for name in ("00", "01"):
        folder = dataset / "sequences" / name
        scans = sorted((folder / "velodyne").glob("*.bin"))
        assert [p.name for p in scans] == [f"{i:06d}.bin" for i in range(SCANS)]
        assert sorted(p.name for p in (folder / "labels").glob("*.label")) == [
            f"{i:06d}.label" for i in range(SCANS)
        ]
        for scan in scans:
            size = scan.stat().st_size
            assert size % 16 == 0 and size > 16 * 50_000
            assert (folder / "labels" / f"{scan.stem}.label").stat().st_size == size // 4
            points = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
            ranges = np.linalg.norm(points[:, :3], axis=1)
            assert np.isfinite(points).all()
            assert ranges.min() > 0.5 and ranges.max() <= 121.0
            assert points[:, 3].min() >= 0.0 and points[:, 3].max() <= 1.0
        times = np.loadtxt(folder / "times.txt")
        np.testing.assert_allclose(times, np.arange(SCANS) * 0.1, atol=1e-9)
        calibration = dict(
            line.split(":", 1) for line in (folder / "calib.txt").read_text().splitlines()
        )
        assert sorted(calibration) == ["P0", "P1", "P2", "P3", "Tr"]
        assert all(len(value.split()) == 12 for value in calibration.values())
        assert (folder / "poses.txt").read_text() == (dataset / "poses" / f"{name}.txt").read_text()
        poses = _matrices(folder / "poses.txt")
        assert poses.shape == (SCANS, 4, 4)
        np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)


def test_kitti_reader_reads_the_output(dataset: Path) -> None:
    assert KittiSequence.sequences(dataset) == ["00", "01"]
    sequence = KittiSequence(dataset, "01")
    assert len(sequence) == SCANS
    scan = sequence.scan(2)
    assert scan.labels is not None and len(scan.labels) == len(scan.points)
    assert scan.stamp == pytest.approx(0.2)
    assert sequence.poses is not None and sequence.poses.shape == (SCANS, 4, 4)
    np.testing.assert_allclose(sequence.poses[0], np.eye(4), atol=1e-9)
    travelled = np.linalg.norm(sequence.poses[-1, :3, 3])
    assert travelled < 15.0 * 0.1 * SCANS  # at most 15 m/s


def test_labels_cover_every_point(dataset: Path) -> None:
    things = [
        semantic.CAR,
        semantic.BICYCLE,
        semantic.PERSON,
        semantic.BICYCLIST,
        semantic.MOVING_CAR,
        semantic.MOVING_PERSON,
        semantic.MOVING_BICYCLIST,
    ]
    seen: set[int] = set()
    for scan in sorted((dataset / "sequences").glob("*/velodyne/*.bin")):
        points = np.fromfile(scan, dtype="<f4").reshape(-1, 4)
        labels = np.fromfile(scan.parent.parent / "labels" / f"{scan.stem}.label", dtype="<u4")
        assert len(labels) == len(points)
        classes = labels & 0xFFFF
        instance = labels >> 16
        assert set(np.unique(classes).tolist()) <= semantic.KNOWN_IDS - {semantic.UNLABELED}
        thing = np.isin(classes, things)
        assert (instance[thing] > 0).all() and (instance[~thing] == 0).all()
        seen |= set(np.unique(classes).tolist())
    assert {semantic.ROAD, semantic.SIDEWALK, semantic.BUILDING, semantic.VEGETATION} <= seen


def test_class_table_is_consistent() -> None:
    ids = [c.id for c in semantic.CLASSES]
    assert len(ids) == len(set(ids)) == len(semantic.KNOWN_IDS)
    reflectance, colours = semantic.reflectance_table(), semantic.colour_table()
    for semantic_class in semantic.CLASSES:
        assert reflectance[semantic_class.id] == pytest.approx(semantic_class.reflectance)
        assert tuple(colours[semantic_class.id]) == semantic_class.colour


def test_camera_poses_invert_to_lidar_poses() -> None:
    angle = 0.3
    lidar = np.tile(np.eye(4), (2, 1, 1))
    lidar[0, :3, 3] = (100.0, -20.0, 1.73)
    lidar[1, :2, :2] = [[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]]
    lidar[1, :3, 3] = (103.0, -19.0, 1.75)
    cameras = camera_poses(lidar)
    recovered = np.linalg.inv(CALIBRATION_TR) @ cameras @ CALIBRATION_TR
    np.testing.assert_allclose(recovered, np.linalg.inv(lidar[0]) @ lidar, atol=1e-12)


@pytest.fixture(scope="module")
def static_drive(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, SequenceSimulator]:
    """One sequence without motion distortion, every third scan of 16 (the car moves)."""
    out = tmp_path_factory.mktemp("static")
    write_dataset(out, 1, 16, seed=11, config=STATIC)
    return out, SequenceSimulator(STATIC, 11, 0, 16)


def _world_points(out: Path, index: int, label: int) -> np.ndarray:
    """World (first-scan LiDAR frame) x, y, z of the points of class `label` of scan `index`."""
    sequence = KittiSequence(out, "00")
    assert sequence.poses is not None
    scan = sequence.scan(index)
    assert scan.labels is not None
    points = scan.points[(scan.labels & 0xFFFF) == label, :3].astype(np.float64)
    return points @ sequence.poses[index, :3, :3].T + sequence.poses[index, :3, 3]


def test_poles_stay_where_they_are(static_drive: tuple[Path, SequenceSimulator]) -> None:
    """Pole points of every scan, taken to the world with the written poses, lie on the surface
    of the simulator's pole cylinders within the range noise."""
    out, simulator = static_drive
    world = simulator.world.primitives
    poles = (world.label == semantic.POLE) & (world.kind == Kind.CYLINDER)
    first = simulator.pose(0)
    for index in (0, 5, 10, 15):
        points = _world_points(out, index, semantic.POLE)
        assert len(points) > 50
        absolute = points @ first[:3, :3].T + first[:3, 3]
        tree = cKDTree(world.center[poles])
        distance, nearest = tree.query(absolute[:, :2])
        on_surface = np.abs(distance - world.half[poles][nearest, 0])
        assert np.median(on_surface) < 0.02
        assert np.quantile(on_surface, 0.9) < 0.06  # lamp arms are boxes, a few points are off axis


def test_buildings_keep_their_world_position(static_drive: tuple[Path, SequenceSimulator]) -> None:
    """Building points of a later scan meet those of the first scan in the world, and would not
    if the poses were ignored."""
    out, simulator = static_drive
    reference = cKDTree(_world_points(out, 0, semantic.BUILDING))
    later = _world_points(out, 15, semantic.BUILDING)
    distance, _ = reference.query(later)
    print("building nearest-neighbour distance, median", np.median(distance))
    assert np.median(distance) < 0.15
    moved = np.linalg.norm(simulator.pose(15)[:3, 3] - simulator.pose(0)[:3, 3])
    assert moved > 1.0
    sequence = KittiSequence(out, "00")
    raw = sequence.scan(15)
    assert raw.labels is not None
    unposed = raw.points[(raw.labels & 0xFFFF) == semantic.BUILDING, :3]
    print("without poses", np.median(reference.query(unposed)[0]))
    assert np.median(reference.query(unposed)[0]) > 4 * np.median(distance)


def test_road_is_level_in_the_world(static_drive: tuple[Path, SequenceSimulator]) -> None:
    out, simulator = static_drive
    first = simulator.pose(0)
    for index in (0, 15):
        road = _world_points(out, index, semantic.ROAD) @ first[:3, :3].T + first[:3, 3]
        near = np.linalg.norm(road[:, :2] - simulator.pose(index)[:2, 3], axis=1) < 20.0
        assert np.abs(np.median(road[near, 2])) < 0.01
        assert np.std(road[near, 2]) < 0.03


def test_same_seed_same_bytes_other_seed_other_scans(tmp_path: Path) -> None:
    config = SimulationConfig()
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        write_dataset(tmp_path / name, 1, 3, seed=seed, config=config)
    files = sorted(
        p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file()
    )
    assert len(files) == 3 + 3 + 4
    match, mismatch, errors = filecmp.cmpfiles(tmp_path / "a", tmp_path / "b", files, shallow=False)
    assert not mismatch and not errors and len(match) == len(files)
    scan = Path("sequences/00/velodyne/000001.bin")
    assert (tmp_path / "a" / scan).read_bytes() != (tmp_path / "c" / scan).read_bytes()


def test_a_scan_does_not_depend_on_the_scans_before_it() -> None:
    forward = SequenceSimulator(STATIC, 9, 2, 4)
    backward = SequenceSimulator(STATIC, 9, 2, 4)
    later = backward.scan(3)
    forward.scan(0)
    np.testing.assert_array_equal(forward.scan(3).points, later.points)


def test_motion_distortion_bends_scans_of_a_moving_car() -> None:
    distorted = SequenceSimulator(SimulationConfig(), 2, 0, 30)
    steady = SequenceSimulator(STATIC, 2, 0, 30)
    speed = np.linalg.norm(distorted.pose(29)[:3, 3] - distorted.pose(28)[:3, 3]) / 0.1
    assert speed > 2.0
    a, b = distorted.scan(29).points, steady.scan(29).points
    assert not np.array_equal(a, b)
    shift = cKDTree(b[:, :3]).query(a[:, :3])[0]
    assert np.median(shift) < speed * distorted.config.sensor.period


def test_sensor_geometry() -> None:
    sensor = SensorConfig()
    elevation = np.degrees(sensor.elevations())
    assert len(elevation) == BEAMS and np.all(np.diff(elevation) < 0)
    assert 1.5 < elevation[0] < 2.5 and -25.5 < elevation[-1] < -24.0
    upper, lower = np.diff(elevation[:32]), np.diff(elevation[32:])
    assert np.allclose(upper, upper[0]) and -0.4 < upper[0] < -0.3
    assert np.allclose(lower, lower[0]) and -0.55 < lower[0] < -0.45
    step = 360.0 / sensor.azimuth_steps
    assert 0.08 <= step <= 0.17
    blocked = sensor.ego_blocked()
    azimuth = np.degrees(sensor.column_azimuths())
    assert blocked[-1, np.abs(azimuth) > 175].all()  # boot behind the car
    assert not blocked[:32].any()  # the upper block clears the car
    with pytest.raises(ValueError, match="at least 1 laser"):
        dataclasses.replace(sensor, lasers_per_block=0)


def test_realism_against_the_real_sample(shared_dir: Path) -> None:
    """Points, valid pixels, range histogram and row fill of simulated scans (5 scans spread
    over each of 8 drives of 30 s) within a factor of 1.5 of the real sample."""
    real = realism.read_scans(shared_dir / "data" / "kitti_sample")
    real_stats = realism.mean_statistics([realism.scan_statistics(p) for p in real])
    assert 120_000 < real_stats.points < 126_000
    assert 0.74 < real_stats.valid_fraction < 0.77
    config = SimulationConfig()
    simulated = []
    for sequence in range(8):
        simulator = SequenceSimulator(config, 1, sequence, 300)
        simulated += [realism.scan_statistics(simulator.scan(i).points) for i in range(0, 300, 60)]
    comparisons = realism.compare(realism.mean_statistics(simulated), real_stats)
    table = realism.format_table(comparisons, len(simulated), len(real))
    print(table)
    assert [c.name for c in comparisons if not c.ok] == [], table


def test_realism_pictures(tmp_path: Path, shared_dir: Path) -> None:
    real = realism.read_scans(shared_dir / "data" / "kitti_sample", limit=1)[0]
    scan = SequenceSimulator(STATIC, 1, 0, 1).scan(0)
    paths = realism.write_pictures(scan.points, scan.labels, real, tmp_path)
    assert [p.name for p in paths] == ["range_images.png", "birds_eye.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--sequences", "-1", "--scans", "2", "--seed", "0"], "must be at least 1"),
        (["--sequences", "1", "--scans", "0", "--seed", "0"], "must be at least 1"),
        (["--sequences", "1", "--scans", "2", "--seed", "-3"], "must not be negative"),
        (["--sequences", "1", "--scans", "x", "--seed", "0"], "expected a whole number"),
        (
            ["--sequences", "5", "--scans", "1", "--seed", "0", "--first-sequence", "97"],
            "two digits",
        ),
        (
            ["--sequences", "1", "--scans", "1", "--seed", "0", "--real", "/nowhere"],
            "only used with --realism",
        ),
    ],
)
def test_cli_rejects_bad_arguments(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], argv: list[str], message: str
) -> None:
    with pytest.raises(SystemExit) as exit_info:
        simulate.main(["--out", str(tmp_path / "out"), *argv])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_cli_rejects_unusable_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    base = ["--sequences", "1", "--scans", "1", "--seed", "0"]
    with pytest.raises(SystemExit):
        simulate.main(["--out", str(blocker), *base])
    assert "is not a folder" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        simulate.main(["--out", str(blocker / "below"), *base])
    assert "not writable" in capsys.readouterr().err
    (tmp_path / "kitti" / "sequences" / "00").mkdir(parents=True)
    with pytest.raises(SystemExit):
        simulate.main(["--out", str(tmp_path / "kitti"), *base])
    assert "--overwrite" in capsys.readouterr().err
    assert simulate.main(["--out", str(tmp_path / "kitti"), *base, "--overwrite"]) == 0
    assert "simulated 1 sequence(s) x 1 scans" in capsys.readouterr().out
