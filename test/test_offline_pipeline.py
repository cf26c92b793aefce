"""The offline pipeline: windows of P consecutive scans with the F scans that really came next,
on the real KITTI sample, and never across a reset of the ScanWindow."""

from __future__ import annotations

import numpy as np
import pytest

from pcpnet_ros.evaluation.windows import evaluation_windows
from pcpnet_ros.range_image import KITTI_HDL64, project, reproject
from pcpnet_ros.scan import Scan
from pcpnet_ros.sources.kitti import KittiSequence

PERIOD_NS = 100_000_000


def restamped(
    points: list[np.ndarray], stamps_ns: list[int], frames: list[str] | None = None
) -> list[Scan]:
    """The sample's scans, cycled, with other stamps (and frames)."""
    frames = frames or ["velodyne"] * len(stamps_ns)
    return [
        Scan(stamp, frame, points[i % len(points)])
        for i, (stamp, frame) in enumerate(zip(stamps_ns, frames, strict=True))
    ]


def indices(scans: list[Scan], past: int = 2, future: int = 2) -> list[tuple[int, ...]]:
    return [w.indices for w in evaluation_windows(scans, past, future, KITTI_HDL64)]


def test_the_sample_is_one_window_of_its_own_scans(
    kitti_sample_sequence: KittiSequence, kitti_sample_points: list[np.ndarray]
):
    sample, points = kitti_sample_sequence, kitti_sample_points
    (window,) = evaluation_windows(sample, 5, 5, KITTI_HDL64)
    images = [project(p).range for p in points]
    assert window.indices == tuple(range(10))
    assert np.array_equal(window.past.ranges, np.stack(images[:5]))
    assert window.past.stamp_ns == sample.stamps_ns[4]
    assert window.past.scan_period_ns == PERIOD_NS
    assert all(np.array_equal(a, b) for a, b in zip(window.past_points, points[:5], strict=True))
    assert np.array_equal(window.future_range, np.stack(images[5:]))
    truth = [reproject(image) for image in images[5:]]
    assert all(np.array_equal(a, b) for a, b in zip(window.future_points, truth, strict=True))
    assert window.poses is None
    assert window.past_poses is None


def test_every_window_of_a_steady_stream(kitti_sample_points: list[np.ndarray]):
    scans = restamped(kitti_sample_points, [k * PERIOD_NS for k in range(7)])
    assert indices(scans) == [(0, 1, 2, 3), (1, 2, 3, 4), (2, 3, 4, 5), (3, 4, 5, 6)]


@pytest.mark.parametrize(
    ("stamps", "frames"),
    [
        ([0, 1, 2, 3, 50, 51, 52, 53], None),  # a pause
        ([0, 1, 2, 3, 5, 6, 7, 8], None),  # one scan lost
        ([0, 1, 2, 3, 1, 2, 3, 4], None),  # the stamps went back (a bag looped)
        ([0, 1, 2, 3, 4, 5, 6, 7], ["a"] * 4 + ["b"] * 4),  # another sensor frame
    ],
)
def test_no_window_spans_a_reset(
    kitti_sample_points: list[np.ndarray], stamps: list[int], frames: list[str] | None
):
    scans = restamped(kitti_sample_points, [s * PERIOD_NS for s in stamps], frames)
    assert indices(scans) == [(0, 1, 2, 3), (4, 5, 6, 7)]


def test_a_duplicate_is_dropped_not_a_break(kitti_sample_points: list[np.ndarray]):
    scans = restamped(kitti_sample_points, [s * PERIOD_NS for s in (0, 1, 1, 2, 3, 4)])
    assert indices(scans) == [(0, 1, 3, 4), (1, 3, 4, 5)]


def test_poses_travel_when_every_scan_has_one(kitti_sample_points: list[np.ndarray]):
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 0, 3] = np.arange(5)
    scans = [
        Scan(k * PERIOD_NS, "velodyne", kitti_sample_points[k], pose=poses[k]) for k in range(5)
    ]
    first, second = evaluation_windows(scans, 2, 2, KITTI_HDL64)
    assert first.poses is not None
    assert np.array_equal(first.poses, poses[:4])
    assert np.array_equal(first.past_poses, poses[:2])
    unposed = [*scans[:4], Scan(4 * PERIOD_NS, "velodyne", kitti_sample_points[4])]
    assert [w.poses is None for w in evaluation_windows(unposed, 2, 2, KITTI_HDL64)] == [
        False,
        True,
    ]
    assert second.indices == (1, 2, 3, 4)
