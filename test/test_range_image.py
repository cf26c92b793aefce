"""Projection and re-projection against the reference implementation's output on real scans."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from numpy._core import _multiarray_umath as numpy_core

from pcpnet_ros.batch_projection import project_batch
from pcpnet_ros.range_image import (
    EMPTY,
    KITTI_HDL64,
    NUSCENES_HDL32,
    PRESETS,
    RangeImageError,
    SensorGeometry,
    project,
    reproject,
    reprojection_factors,
)
from pcpnet_ros.sources.kitti import KittiSequence

from projection_edges import edge_points, exact_coordinates


@pytest.fixture(scope="module")
def official(shared_dir: Path) -> dict[str, np.ndarray]:
    return dict(np.load(shared_dir / "fixtures" / "projection_official.npz"))


@pytest.mark.parametrize("scan_number", [0, 9])
def test_projection_matches_reference(official, kitti_sample_sequence, scan_number):
    """Equal to the reference's pixels except where a point lies within float32 rounding of a
    pixel edge (there the reference's float32 atan2 / asin decided, on its CPU)."""
    scan = kitti_sample_sequence.scan(scan_number)
    projection = project(scan.points)
    reference_range = official[f"range_{scan_number}"]
    reference_index = official[f"index_{scan_number}"]
    edges, unsettled = edge_points(scan.points, KITTI_HDL64)
    assert 0 < edges < 0.005 * len(scan.points)

    differs = ~np.isclose(projection.range, reference_range, atol=1e-6, rtol=0)
    assert not (differs & ~unsettled).any()
    assert differs.sum() <= 2 * edges  # a point that moved changes at most its two pixels
    assert differs.sum() < 20
    settled = ~unsettled
    np.testing.assert_array_equal(projection.valid[settled], reference_range[settled] > 0)

    depth = np.linalg.norm(scan.points[:, :3], axis=1)
    same = projection.index == reference_index
    # Where the winners differ, both are points at exactly the pixel's range: a tie the
    # reference breaks by its (unstable) sort order, so the nearest point is not unique there.
    for row, column in np.argwhere(~same & settled):
        ours, theirs = projection.index[row, column], reference_index[row, column]
        assert depth[ours] == depth[theirs] == projection.range[row, column]
    assert same.mean() > 0.9999
    np.testing.assert_allclose(
        projection.xyz[same], official[f"xyz_{scan_number}"][same], atol=1e-6, rtol=0
    )
    np.testing.assert_array_equal(projection.xyz[~projection.valid], EMPTY)


def _edge_straddling_points(geometry: SensorGeometry) -> list[np.ndarray]:
    """For every column edge and every row edge, a float32 point at its direction rounded, so
    within a few float32 ulps of it, and points exactly on an edge (x = y, y = 0): three groups,
    each point alone in its pixel within its group (column edges on alternate rows)."""
    height, width = geometry.shape
    column = np.arange(1, width)
    yaw = np.pi * (2.0 * column / width - 1.0)
    pitch = (1.0 - (np.arange(height) + 0.5) / height) * geometry.fov - abs(geometry.fov_down)
    row_pitch = pitch[column % 2 * (height // 2) + column % (height // 2)]
    across = np.stack(
        [np.cos(row_pitch) * np.cos(-yaw), np.cos(row_pitch) * np.sin(-yaw), np.sin(row_pitch)],
        axis=1,
    )
    edge_pitch = (1.0 - np.arange(1, height) / height) * geometry.fov - abs(geometry.fov_down)
    yaw_mid = np.pi * (2.0 * (np.arange(1, height) * 37 % width + 0.5) / width - 1.0)
    down = np.stack(
        [np.cos(edge_pitch) * np.cos(-yaw_mid), np.cos(edge_pitch) * np.sin(-yaw_mid),
         np.sin(edge_pitch)],
        axis=1,
    )  # fmt: skip
    exact = np.array([[7.0, 7.0, 0.0], [5.0, 0.0, 0.0]])
    return [(group * 20.0).astype(np.float32) for group in (across, down, exact)]


@pytest.mark.parametrize("geometry", [KITTI_HDL64, NUSCENES_HDL32], ids=["hdl64", "hdl32"])
def test_points_on_pixel_edges_get_the_pixel_of_their_exact_coordinates(geometry):
    """The pixel is the floor of the float64 coordinates, which do not depend on the CPU's atan2 /
    asin; a float32 projection puts many of these points on the other side."""
    groups = _edge_straddling_points(geometry)
    points = np.concatenate(groups)
    column, row = exact_coordinates(points, geometry)
    expected = np.stack(
        [
            np.clip(np.floor(row), 0, geometry.height - 1),
            np.clip(np.floor(column), 0, geometry.width - 1),
        ],
        axis=1,
    ).astype(int)
    # numpy's float64 functions may differ from project's in the last bit: skip points that
    # close to an edge (only the exact ones, checked below)
    ambiguous = (np.abs(column - np.rint(column)) < 1e-9 * geometry.width) | (
        np.abs(row - np.rint(row)) < 1e-9 * geometry.height
    )
    landed = []
    for group in groups:
        projection = project(group, geometry)
        pixels = np.full((len(group), 2), -1)
        pixels[projection.index[projection.valid]] = np.argwhere(projection.valid)
        assert (pixels >= 0).all()  # every point alone in its pixel
        landed.append(pixels)
    landed = np.concatenate(landed)
    np.testing.assert_array_equal(landed[~ambiguous], expected[~ambiguous])
    # on an edge exactly: x = y (yaw -pi/4, a quarter turn from column W/2) and y = 0
    assert landed[-2:, 1].tolist() == [geometry.width * 3 // 8, geometry.width // 2]
    # the float32 formula in the reference's order floors many of them to the other side
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    depth = np.linalg.norm(points, axis=1)
    column32 = (np.float32(0.5) * (-np.arctan2(y, x) / np.float32(np.pi) + np.float32(1.0))) * (
        np.float32(geometry.width)
    )
    row32 = (
        np.float32(1.0)
        - (np.arcsin(z / depth) + np.float32(abs(geometry.fov_down))) / np.float32(geometry.fov)
    ) * np.float32(geometry.height)
    moved = (np.floor(column32) != np.floor(column)) | (np.floor(row32) != np.floor(row))
    assert moved[~ambiguous].sum() > 0


_PROJECT_SAMPLE = """
import sys
import numpy as np
import torch
from pcpnet_ros.batch_projection import project_batch
from pcpnet_ros.range_image import project
from pcpnet_ros.sources.kitti import KittiSequence
scans = [scan.points for scan in KittiSequence(sys.argv[1], "91")]
images = {f"index_{i}": project(points).index for i, points in enumerate(scans)}
images.update(
    {f"batch_{i}": project_batch(torch.from_numpy(p)[None])[0].numpy() for i, p in enumerate(scans)}
)
np.savez(sys.argv[2], **images)
"""


def test_projection_is_the_same_under_every_simd_dispatch(shared_dir, tmp_path):
    """numpy picks its atan2 / asin code by CPU (SVML on AVX-512, libm below), torch its own:
    the same pixels with their dispatch capped at each level this CPU has, as on CPUs without
    them (issue 16: two pixels of scan 9 swapped on an AVX2-only EPYC)."""
    found = numpy_core.__cpu_features__
    levels = [level for level in numpy_core.__cpu_dispatch__ if found.get(level)]
    # numpy capped below each level it found (AVX2 on an AVX-512 CPU, ...), then numpy's and
    # torch's baselines
    runs = [{"NPY_DISABLE_CPU_FEATURES": " ".join(levels[k:])} for k in range(1, len(levels))]
    runs.append({"NPY_DISABLE_CPU_FEATURES": " ".join(levels), "ATEN_CPU_CAPABILITY": "default"})
    results = []
    for number, settings in enumerate(runs):
        out = tmp_path / f"run_{number}.npz"
        subprocess.run(
            [sys.executable, "-c", _PROJECT_SAMPLE, str(shared_dir / "data" / "kitti_sample"), out],
            env={**os.environ, **settings},
            check=True,
        )
        results.append(np.load(out))
    for number in range(10):
        points = KittiSequence(shared_dir / "data" / "kitti_sample", "91").scan(number).points
        index = project(points).index
        batch = project_batch(torch.from_numpy(points)[None])[0].numpy()
        for settings, result in zip(runs, results, strict=True):
            assert np.array_equal(result[f"index_{number}"], index), settings
            assert np.array_equal(result[f"batch_{number}"], batch), settings


def test_reprojection_factors_match_reference(official):
    factors = reprojection_factors(KITTI_HDL64)
    for axis, name in enumerate("xyz"):
        np.testing.assert_allclose(
            factors[..., axis], official[f"reproject_{name}_factor"], atol=1e-6, rtol=0
        )
    assert not factors.flags.writeable


def test_reproject_gives_points_at_the_pixel_ranges(official):
    ranges = official["range_0"]
    points = reproject(ranges, KITTI_HDL64)
    valid = ranges > 0
    assert points.shape == (valid.sum(), 3)
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), ranges[valid], rtol=1e-5)
    # Re-projected pixel corners land within one pixel's angle of the original points.
    original = official["xyz_0"][valid]
    angle = np.arccos(np.clip(np.sum(points * original, axis=1) / ranges[valid] ** 2, -1.0, 1.0))
    pixel_diagonal = np.hypot(KITTI_HDL64.fov / 64, 2 * np.pi / 2048)
    assert np.percentile(angle, 99) <= pixel_diagonal * 1.01


def test_projection_drops_zero_and_non_finite_points(kitti_sample_sequence):
    points = kitti_sample_sequence.scan(0).points.copy()
    reference = project(points)
    corrupted = np.concatenate(
        [
            points,
            np.array(
                [[0, 0, 0, 0], [np.nan, 1, 1, 0], [np.inf, 0, 0, 0], [1, -np.inf, 2, 0]],
                dtype=np.float32,
            ),
        ]
    )
    projection = project(corrupted)
    assert np.isfinite(projection.range).all()
    np.testing.assert_array_equal(projection.range, reference.range)
    np.testing.assert_array_equal(projection.index, reference.index)


def test_projection_keeps_indices_of_the_input_after_dropping_points(kitti_sample_sequence):
    points = kitti_sample_sequence.scan(3).points
    shuffled_in = np.concatenate([np.full((5, 4), np.nan, np.float32), points])
    projection = project(shuffled_in)
    valid = projection.valid
    np.testing.assert_array_equal(shuffled_in[projection.index[valid], :3], projection.xyz[valid])


def test_out_of_fov_points_are_clamped_into_the_border_rows():
    points = np.array([[10.0, 0.0, 10.0], [10.0, 0.0, -10.0], [-5.0, 0.1, 0.0]], np.float32)
    projection = project(points)
    rows = np.argwhere(projection.valid)[:, 0]
    assert sorted(rows.tolist()) == [0, 6, 63]  # pitch 0 -> (3 / 28) * 64 = 6.86


def test_batch_projection_equals_single_scan_projection(kitti_sample_sequence):
    scans = [kitti_sample_sequence.scan(i).points for i in (0, 5)]
    length = max(len(s) for s in scans)
    batch = torch.zeros((2, length, 4))
    for number, points in enumerate(scans):
        batch[number, : len(points)] = torch.from_numpy(points)
    counts = torch.tensor([len(s) for s in scans])
    images = project_batch(batch, KITTI_HDL64, counts).numpy()
    for number, points in enumerate(scans):
        # torch's float32 atan2 / asin differ from numpy's in the last bit, but not where it
        # decides a pixel: the same pixels, the same float32 depths
        np.testing.assert_array_equal(images[number], project(points).range)
    on_edges = torch.from_numpy(np.concatenate(_edge_straddling_points(KITTI_HDL64)))
    np.testing.assert_array_equal(
        project_batch(on_edges[None]).numpy()[0], project(on_edges.numpy()).range
    )


def test_presets():
    assert KITTI_HDL64.shape == (64, 2048)
    assert (KITTI_HDL64.fov_up_deg, KITTI_HDL64.fov_down_deg) == (3.0, -25.0)
    assert (KITTI_HDL64.min_range, KITTI_HDL64.max_range) == (1.0, 85.0)
    assert NUSCENES_HDL32.shape == (32, 1024)
    assert (NUSCENES_HDL32.fov_up_deg, NUSCENES_HDL32.fov_down_deg) == (10.0, -30.0)
    assert PRESETS["kitti_hdl64"] is KITTI_HDL64
    assert SensorGeometry.from_dict(KITTI_HDL64.to_dict()) == KITTI_HDL64


def test_projection_on_another_geometry():
    points = np.random.default_rng(0).normal(size=(5000, 3)).astype(np.float32) * 10
    projection = project(points, NUSCENES_HDL32)
    assert projection.range.shape == (32, 1024)
    assert projection.valid.sum() > 0
    np.testing.assert_allclose(
        np.linalg.norm(projection.xyz[projection.valid], axis=1), projection.range[projection.valid]
    )


@pytest.mark.parametrize(
    ("bad", "message"),
    [
        (np.zeros((10, 2)), "points must be an"),
        (np.zeros(10), "points must be an"),
    ],
)
def test_bad_points_are_rejected(bad, message):
    with pytest.raises(RangeImageError, match=message):
        project(bad)


def test_bad_geometry_and_reprojection_shape_are_rejected():
    with pytest.raises(RangeImageError, match="fov_up_deg"):
        SensorGeometry(64, 2048, -30.0, 3.0, 1.0, 85.0)
    with pytest.raises(RangeImageError, match="min_range"):
        SensorGeometry(64, 2048, 3.0, -25.0, 90.0, 85.0)
    with pytest.raises(RangeImageError, match="lacks 'width'"):
        SensorGeometry.from_dict({"height": 64})
    with pytest.raises(RangeImageError, match="range image must be"):
        reproject(np.zeros((32, 1024)), KITTI_HDL64)


def test_empty_scan_gives_empty_image():
    projection = project(np.zeros((0, 4), np.float32))
    assert (projection.range == EMPTY).all()
    assert not projection.valid.any()


def test_scan_of_only_invalid_points_gives_empty_image():
    points = np.array([[np.nan, 0, 0], [0, 0, 0]], np.float32)
    projection = project(points)
    assert not projection.valid.any()
    assert (projection.index == -1).all()
