"""Baselines and KISS-ICP odometry on the ten real KITTI scans, and on exactly known motion; one
odometry over a stream gives every evaluation window its poses."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest

from pcpnet_ros.baselines import (
    BaselineError,
    constant_velocity,
    fill_empty_holes,
    fill_holes,
    last_motion,
    nearest_neighbour,
    predict_constant_velocity,
    repeat_last,
    rigid_world,
)
from pcpnet_ros.evaluation.windows import evaluation_windows
from pcpnet_ros.metrics import chamfer_distance
from pcpnet_ros.odometry import OdometryError, StreamOdometry, kiss_icp_poses
from pcpnet_ros.range_image import KITTI_HDL64, project, reproject
from pcpnet_ros.sources.kitti import KittiSequence

from paused_sample import paused_sample

PAST = FUTURE = 5


@pytest.fixture(scope="module")
def poses(kitti_sample_points: list[np.ndarray]) -> np.ndarray:
    return kiss_icp_poses(kitti_sample_points)


def test_kiss_icp_sees_steady_forward_driving(poses: np.ndarray):
    steps = np.linalg.solve(poses[:-1], poses[1:])
    translation = steps[:, :3, 3]
    length = np.linalg.norm(translation, axis=1)
    yaw = np.degrees(np.arctan2(steps[:, 1, 0], steps[:, 0, 0]))
    assert np.allclose(poses[0], np.eye(4))
    # a car at 10 Hz: 5..15 m/s, straight ahead (x forward), every step alike, gentle turn
    assert np.all((length > 0.5) & (length < 1.5))
    assert np.all(translation[:, 0] > 0.97 * length)
    assert np.ptp(length) < 0.25 * np.median(length)
    assert np.all(np.abs(yaw) < 1.0)
    assert np.all(np.sign(yaw) == np.sign(np.median(yaw)))


def test_constant_velocity_beats_repeat_last_on_real_scans(kitti_sample_points: list[np.ndarray]):
    past = kitti_sample_points[:PAST]
    truth = [reproject(project(scan).range) for scan in kitti_sample_points[PAST:]]
    last = repeat_last(np.stack([project(scan).range for scan in past]), FUTURE)
    moved = predict_constant_velocity(past, FUTURE)
    repeated = [chamfer_distance(reproject(image), t) for image, t in zip(last, truth, strict=True)]
    constant = [
        chamfer_distance(reproject(image), t) for image, t in zip(moved, truth, strict=True)
    ]
    assert np.all(np.array(constant) < np.array(repeated))
    assert np.all(np.diff(repeated) > 0)  # the scene drifts away from a frozen scan


def test_constant_velocity_reproduces_an_exactly_moved_scan(kitti_sample_points: list[np.ndarray]):
    points = kitti_sample_points[4]
    step = np.array([0.8, 0.1, 0.0])
    poses = np.tile(np.eye(4), (3, 1, 1))
    poses[1:, :3, 3] = [step, 2 * step]  # the sensor moves by `step` each scan
    predicted = predict_constant_velocity([points, points, points], 3, poses=poses)
    for k, image in enumerate(predicted, start=1):
        expected = project((points[:, :3].astype(np.float64) - k * step).astype(np.float32))
        np.testing.assert_array_equal(image, expected.range)


def test_constant_velocity_rotates_with_the_sensor():
    points = np.array([[10.0, 0.0, 0.0]], dtype=np.float32)
    quarter = np.array([[0.0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])  # yaw +90 deg
    images = constant_velocity(points, quarter, 2)
    # after +90 deg the point lies at -90 deg (y = -10), after +180 deg behind (x = -10)
    assert np.allclose(reproject(images[0])[0, :2], [0, -10], atol=0.05)
    assert np.allclose(reproject(images[1])[0, :2], [-10, 0], atol=0.05)


def test_repeat_last_and_last_motion():
    past = np.arange(2 * 2 * 3, dtype=np.float32).reshape(2, 2, 3)
    assert np.array_equal(repeat_last(past, 3), np.stack([past[1]] * 3))
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[:, :3, 3] = [[1, 0, 0], [3, 0, 0]]
    assert np.allclose(last_motion(poses)[:3, 3], [2, 0, 0])


def test_baselines_reject_bad_inputs():
    with pytest.raises(BaselineError, match="future_steps"):
        repeat_last(np.zeros((1, 2, 2)), 0)
    with pytest.raises(BaselineError, match=r"\[P, H, W\]"):
        repeat_last(np.zeros((2, 2)), 1)
    with pytest.raises(BaselineError, match="poses"):
        last_motion(np.eye(4)[None])
    with pytest.raises(BaselineError, match="motion"):
        constant_velocity(np.zeros((3, 3)), np.eye(3), 1)
    with pytest.raises(BaselineError, match=">= 2 past scans"):
        predict_constant_velocity([np.ones((5, 3))], 1)
    with pytest.raises(OdometryError, match=r"scan 0: a scan has .* points between"):
        kiss_icp_poses([np.ones((5, 3))])


def test_rigid_world_is_constant_velocity_for_one_scan_and_fills_only_holes(
    kitti_sample_points, poses
):
    past, motion_poses = kitti_sample_points[:PAST], poses[:PAST]
    constant = predict_constant_velocity(past, FUTURE, poses=motion_poses)
    one = rigid_world(past, motion_poses, FUTURE, scans=1)
    np.testing.assert_array_equal(one, constant)
    newest = project(past[-1]).range
    filled = rigid_world(
        past, motion_poses, FUTURE, scans=1, newest_range=newest, neighbours=(0, 0)
    )
    holes = (constant < 0) & (newest > 0)
    assert holes.any()
    np.testing.assert_array_equal(filled[~holes], constant[~holes])
    np.testing.assert_array_equal(filled[holes], np.broadcast_to(newest, filled.shape)[holes])
    # with neighbours (the default), a hole takes the nearest range of the 3 x 7 pixels around it
    # where the moved scan has one, else the newest scan's; the newest scan's empty pixels stay
    near = rigid_world(past, motion_poses, FUTURE, scans=1, newest_range=newest)
    nearest = nearest_neighbour(constant, 1, 3)
    np.testing.assert_array_equal(near[~holes], constant[~holes])
    expected = np.where(nearest > 0, nearest, np.broadcast_to(newest, near.shape))
    np.testing.assert_array_equal(near[holes], expected[holes])
    assert ((nearest > 0) & holes).any() and ((nearest < 0) & holes).any()


def test_nearest_neighbour_wraps_columns_not_rows():
    image = np.full((1, 3, 6), -1.0, dtype=np.float32)
    image[0, 0, 0], image[0, 2, 5], image[0, 1, 3] = 5.0, 7.0, 9.0
    expected = [  # a pixel's own range counts
        [5.0, 5.0, 9.0, 9.0, 9.0, 5.0],  # column 0's 5 reaches column 5 (a full turn)
        [5.0, 5.0, 9.0, 9.0, 7.0, 5.0],
        [7.0, -1.0, 9.0, 9.0, 7.0, 7.0],  # rows do not wrap: row 0 is out of row 2's reach
    ]
    np.testing.assert_array_equal(nearest_neighbour(image, 1, 1)[0], expected)
    np.testing.assert_array_equal(nearest_neighbour(image, 0, 0), image)
    np.testing.assert_array_equal(nearest_neighbour(image, 0, 2)[0, 1], [-1.0] + [9.0] * 5)
    np.testing.assert_array_equal(nearest_neighbour(image, 0, 10)[0, 1], [9.0] * 6)  # > a turn


def test_fill_holes_fills_strided_images_in_place():
    images = np.full((2, 3, 12), -1.0, dtype=np.float32)
    view = images[:, :, ::2]  # [2, 3, 6], not contiguous
    view[0, 1, 3] = 9.0
    newest = np.full((3, 6), 4.0, dtype=np.float32)
    newest[2] = -1.0  # the newest scan's empty pixels stay empty
    fill_holes(view, newest, (1, 1))
    expected = np.full((2, 3, 6), 4.0, dtype=np.float32)
    expected[0, :2, 2:5] = 9.0
    expected[:, 2] = -1.0
    np.testing.assert_array_equal(view, expected)
    np.testing.assert_array_equal(images[:, :, 1::2], -1.0)


@pytest.mark.parametrize("neighbours", [(1, 3), (0, 0), (2, 1)])
def test_holes_of_inf_empty_images_are_filled_as_those_of_minus_one_empty_ones(
    kitti_sample_dir: Path, neighbours: tuple[int, int]
):
    """The real sample's first scan moved 1.5 m ahead (holes where it left pixels) filled in
    both representations: fill_empty_holes (inf = empty, the prior's buffers) gives
    fill_holes' ranges everywhere, inf where it leaves -1."""
    scans = KittiSequence(kitti_sample_dir)
    newest = project(scans.scan(0).points, KITTI_HDL64)
    motion = np.eye(4)
    motion[0, 3] = -1.5
    images = constant_velocity(newest.xyz[newest.range > 0], motion, 2, KITTI_HDL64)
    assert ((images < 0) & (newest.range > 0)).sum() > 10_000  # holes to fill
    empty = np.where(images > 0, images, np.float32(np.inf))
    fill_holes(images, newest.range, neighbours)
    fill_empty_holes(empty, newest.range, neighbours)
    np.testing.assert_array_equal(np.where(np.isinf(empty), np.float32(-1.0), empty), images)


def test_one_odometry_over_the_stream_gives_every_window_its_poses(
    kitti_sample_dir: Path, tmp_path: Path, poses: np.ndarray
):
    """The sample twice, 5 s apart, in windows of 2 + 2: each scan is registered once, windows
    that overlap share their scans' poses, and the odometry restarts with the window after the
    pause, so the second run's poses are the first's."""
    copy = paused_sample(kitti_sample_dir, tmp_path / "paused")
    odometry = StreamOdometry()
    windows = list(evaluation_windows(KittiSequence(copy), 2, 2, KITTI_HDL64, odometry=odometry))
    assert [w.indices[0] for w in windows] == [*range(7), *range(10, 17)]
    assert odometry.scans == 10  # the ten scans since the pause, each registered once
    first, second = windows[:7], windows[7:]
    for run in (first, second):
        for window, following in itertools.pairwise(run):
            np.testing.assert_array_equal(following.poses[:-1], window.poses[1:])
        np.testing.assert_array_equal(np.stack([w.poses[0] for w in run]), poses[:7])
    for window in windows:
        assert window.odometry
        np.testing.assert_array_equal(window.past_poses, window.poses[:2])
        np.testing.assert_array_equal(window.past.poses, window.poses[:2])
    without = next(evaluation_windows(KittiSequence(copy), 2, 2, KITTI_HDL64))
    assert without.poses is None and without.past_poses is None and not without.odometry


def test_a_lost_scan_restarts_the_window_but_not_the_odometry(
    kitti_sample_dir: Path, tmp_path: Path
):
    """Scan 4 of the sample lost (its slot in the stamps empty): no window spans the gap, but
    the track goes on (odometry.track_breaks, as in the node), so every pose is that of one
    odometry over the nine scans that came."""
    sample = kitti_sample_dir
    folder = tmp_path / "lost"
    (folder / "velodyne").mkdir(parents=True)
    kept = [n for n in range(10) if n != 4]
    scans = sorted((sample / "velodyne").glob("*.bin"))
    for number, original in enumerate(kept):
        (folder / "velodyne" / f"{number:06d}.bin").symlink_to(scans[original])
    (folder / "times.txt").write_text("".join(f"{0.1 * n:.6f}\n" for n in kept))
    odometry = StreamOdometry()
    windows = list(evaluation_windows(KittiSequence(folder), 2, 2, KITTI_HDL64, odometry=odometry))
    assert [w.indices for w in windows] == [
        (0, 1, 2, 3),
        *((n, n + 1, n + 2, n + 3) for n in range(4, 6)),
    ]
    assert odometry.scans == 9  # never started over
    one_run = kiss_icp_poses([s.xyz for s in KittiSequence(folder)])
    for window in windows:
        np.testing.assert_allclose(window.poses, one_run[list(window.indices)], rtol=0, atol=1e-9)


def test_rigid_world_of_two_scans_beats_constant_velocity_on_the_real_window(
    kitti_sample_points, poses
):
    """The newest two scans moved together, holes filled: below constant velocity on the mean
    over the sample's window (KISS-ICP poses)."""
    past, truth = (
        kitti_sample_points[:PAST],
        [reproject(project(scan).range) for scan in kitti_sample_points[PAST:]],
    )
    constant = predict_constant_velocity(past, FUTURE, poses=poses[:PAST])
    rigid = rigid_world(past, poses[:PAST], FUTURE, newest_range=project(past[-1]).range)

    def scores(images: np.ndarray) -> np.ndarray:
        pairs = zip(images, truth, strict=True)
        return np.array([chamfer_distance(reproject(image), t) for image, t in pairs])

    assert scores(rigid).mean() < scores(constant).mean()


def test_rigid_world_rejects_bad_inputs(kitti_sample_points, poses):
    with pytest.raises(BaselineError, match="pose each"):
        rigid_world(kitti_sample_points[:3], poses[:2], FUTURE)
    with pytest.raises(BaselineError, match="scans must be"):
        rigid_world(kitti_sample_points[:3], poses[:3], FUTURE, scans=4)
    with pytest.raises(BaselineError, match="newest_range"):
        rigid_world(kitti_sample_points[:3], poses[:3], FUTURE, newest_range=np.zeros((2, 2)))
    with pytest.raises(BaselineError, match="neighbours"):
        rigid_world(kitti_sample_points[:3], poses[:3], FUTURE, neighbours=(-1, 0))
