"""Moving objects found in a window without labels, each with its motion of the last step.

The newest two scans are brought into the newest sensor frame by the window's poses. A point
is *seen moving* when the other scan's beams (or, for the newest scan's points, the window's
oldest scan's) passed through where it is now (or was): that scan measured a range beyond it
across the 3 x 3 pixels around its direction, so that place was free then (the test a rigid
world never fails). The points above the ground of both
scans are grouped into objects by their cells in a bird's-eye grid (touching cells, one
object); an object of a vehicle's size with enough points seen moving gets the translation
that carries its older points onto its newer ones (a trimmed, translation-only ICP in the
ground plane). What moved more than `min_step` is a `Mover`: what `moving_world` moves on.
"""

from __future__ import annotations

import functools
import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt
import torch
from scipy import ndimage

from pcpnet_ros.range_image import SensorGeometry
from pcpnet_ros.window import Window

if TYPE_CHECKING:
    from pykdtree.kdtree import KDTree as _KDTree

__all__ = ["TRACKING_VERSION", "Mover", "TrackingConfig", "find_movers"]


def _single_threaded_kd_tree() -> type[_KDTree]:
    """pykdtree's KDTree (faster queries than scipy's cKDTree, the same nearest points), its
    own OpenMP runtime started on one thread: the tracker runs beside KISS-ICP and the network,
    where a second thread would only take their core. OMP_NUM_THREADS is read once, when that
    runtime loads; torch's, loaded before, keeps its own setting."""
    saved = os.environ.get("OMP_NUM_THREADS")
    os.environ["OMP_NUM_THREADS"] = "1"
    try:
        from pykdtree.kdtree import KDTree
    finally:
        if saved is None:
            del os.environ["OMP_NUM_THREADS"]
        else:
            os.environ["OMP_NUM_THREADS"] = saved
    return KDTree


_KD_TREE = _single_threaded_kd_tree()

Points = npt.NDArray[np.float32]
"""Points as rows of coordinates [3, N] (x, y, z): numpy works on a contiguous row many times
faster than on a column of [N, 3] points."""

TRACKING_VERSION = 4
"""Bumped whenever the movers found change (training caches hold moving-world priors)."""

ICP_POINTS = 400
"""The ICP of an object runs on at most about this many of its points per scan (evenly strided)."""

LIFT = 1e3
"""Metres each object's points are shifted along x from the one before in the ICP's shared
KD-tree: far beyond the objects' reach and every query's bound, so no object's nearest point is
another's (a 2D tree: cheaper to query than one with a third coordinate apart)."""

TRIMS = (1.0, 0.6, 0.4, 0.3, 0.3, 0.3)
"""The ICP's iterations: the distance (m) beyond which a pair of points is left out of each."""


@dataclass(frozen=True)
class TrackingConfig:
    """How objects are found and when one counts as moving (metres, points, steps)."""

    stride: int = 2
    """Objects are found on every stride-th row and column of the range images."""
    cell: float = 0.3
    """Bird's-eye grid cell: points in touching cells are one object."""
    reach: float = 50.0
    """Only objects this far from the sensor (horizontally) are looked at."""
    above_ground: float = 0.25
    """A point this far above the lowest point of its 2 m neighbourhood is not ground."""
    free_margin: float = 0.4
    """A beam must pass this far beyond a point (plus 1 % of its range) to call its place free."""
    seen_moving: int = 5
    """Points of an object (both scans together) seen moving before it is tracked."""
    min_points: int = 8
    """Points an object needs in each of the two scans."""
    max_extent: float = 8.0
    """An object longer than this (a wall, a row of parked cars) is the static world."""
    min_step: float = 0.08
    """An object that moved less than this in the last step stands."""
    max_step: float = 2.5
    """No road user moves farther than this in one step (a tracking error)."""
    fit: float = 0.15
    """Mean distance (m) from the moved older points to the newer ones it must stay below."""
    standing: float = 2.0
    """Standing still must fit this many times worse than the motion found."""
    moving_share: float = 0.01
    """Share of an object's points that must be seen moving."""


@dataclass(frozen=True)
class Mover:
    """One moving object: its pixels in the newest scan and in the one before ([H, W] masks)
    and its translation in the last step (newest sensor frame, metres, z = 0)."""

    newest: npt.NDArray[np.bool_]
    previous: npt.NDArray[np.bool_]
    step: npt.NDArray[np.float64]


def _moved(points: Points, pose: npt.NDArray[np.float64]) -> Points:
    """points [3, N] through the 4 x 4 transform pose."""
    rotation, translation = pose[:3, :3].astype(np.float32), pose[:3, 3:].astype(np.float32)
    return rotation @ points + translation


def _around(
    image: npt.NDArray[Any], reduce: np.ufunc, wrap_columns: bool = True
) -> npt.NDArray[Any]:
    """The minimum or maximum (`reduce`: np.minimum, np.maximum) of each pixel's 3 x 3
    neighbourhood in a 2D array, the edge rows repeated, the columns wrapped around (a range
    image's azimuth) or repeated; shifted slices, far cheaper than ndimage's filters."""
    rows = image.copy()
    reduce(rows[1:], image[:-1], out=rows[1:])
    reduce(rows[:-1], image[1:], out=rows[:-1])
    if wrap_columns:
        out = reduce(rows, np.roll(rows, 1, axis=1))
        return reduce(out, np.roll(rows, -1, axis=1), out=out)
    out = rows.copy()
    reduce(out[:, 1:], rows[:, :-1], out=out[:, 1:])
    reduce(out[:, :-1], rows[:, 1:], out=out[:, :-1])
    return out


def _seen_through(
    points: Points, other_range: npt.NDArray[np.float32], geometry: SensorGeometry, margin: float
) -> npt.NDArray[np.bool_]:
    """Which of points [3, N] (in the other scan's sensor frame) that scan's beams passed
    beyond: its range exceeds theirs by margin (+1 %) on all the hit pixels of the 3 x 3 around
    them (an empty pixel is no evidence either way: the beam may have been lost; a slow
    pedestrian's fresh sliver is a few pixels wide, and a dropout beside it must not hide it).
    Points outside the vertical field of view are not seen; pixels as the prior projects them."""
    height, width = geometry.shape
    known = np.where(other_range > 0, other_range, np.float32(np.inf))
    nearest = _around(known, np.minimum).reshape(-1)
    x, y, z = torch.from_numpy(points)  # torch's vectorised atan2, asin
    depth = torch.sqrt(x * x + y * y + z * z)
    column = torch.atan2(y, x).mul_(-0.5 * width / math.pi).add_(0.5 * width)
    row = torch.asin((z / depth.clamp(min=1e-6)).clamp_(-1.0, 1.0))
    row.add_(abs(geometry.fov_down)).mul_(-height / geometry.fov).add_(height)
    in_view = ((row >= 0) & (row < height)).numpy()
    pixel = row.clamp_(0, height - 1).to(torch.int64).mul_(width)
    pixel += column.clamp_(0, width - 1).to(torch.int64)
    nearby = nearest.take(pixel.numpy())
    return in_view & (nearby > depth.numpy() * 1.01 + margin) & np.isfinite(nearby)


def _flat_cells(
    points: Points, size: float, origin: npt.NDArray[np.intp], shape: tuple[int, int]
) -> tuple[npt.NDArray[np.intp], npt.NDArray[np.bool_]]:
    """The flat index in a grid of that shape (cells of `size` metres, its first at `origin`)
    of each of points' [3, N] bird's-eye cells (0 outside the grid), and which are inside."""
    rows = np.floor(points[0] / size).astype(np.intp) - origin[0]
    columns = np.floor(points[1] / size).astype(np.intp) - origin[1]
    inside = (rows >= 0) & (rows < shape[0]) & (columns >= 0) & (columns < shape[1])
    return np.where(inside, rows * shape[1] + columns, 0), inside


@dataclass(frozen=True)
class _Ground:
    """The height of the ground: the lowest point of the 2 m bird's-eye cells around each cell
    (found among every 4th point: the road is dense)."""

    lowest: npt.NDArray[np.float32]
    origin: npt.NDArray[np.intp]

    @classmethod
    def under(cls, points: Points) -> _Ground:
        """The ground under points [3, N] (sensor frame)."""
        origin = np.floor(points[:2].min(axis=1) * 0.5).astype(np.intp)  # floor is monotonic
        shape = (np.floor(points[:2].max(axis=1) * 0.5).astype(np.intp) - origin + 1).tolist()
        cells, _ = _flat_cells(points[:, ::4], 2.0, origin, shape)
        lowest = np.full(shape[0] * shape[1], np.inf, dtype=np.float32)
        np.minimum.at(lowest, cells, points[2, ::4])
        return cls(_around(lowest.reshape(shape), np.minimum, wrap_columns=False), origin)

    def below(self, points: Points, clearance: float) -> npt.NDArray[np.bool_]:
        """Which of points [3, N] are more than clearance above it (none outside its cells)."""
        cells, inside = _flat_cells(points, 2.0, self.origin, self.lowest.shape)
        return inside & (points[2] > self.lowest.reshape(-1).take(cells) + clearance)


def _group_medians(
    values: npt.NDArray[np.float64], groups: npt.NDArray[np.intp], count: int
) -> npt.NDArray[np.float64]:
    """The median (np.median's) of each column of values [N, C] in each of `count` groups,
    NaN where a group has none: one sort per column."""
    sizes = np.bincount(groups, minlength=count)
    starts = np.cumsum(sizes) - sizes
    present = np.flatnonzero(sizes)
    low = starts[present] + (sizes[present] - 1) // 2
    high = starts[present] + sizes[present] // 2
    medians = np.full((count, values.shape[1]), np.nan)
    for column in range(values.shape[1]):
        ordered = values[np.lexsort((values[:, column], groups)), column]
        medians[present, column] = (ordered[low] + ordered[high]) / 2
    return medians


def _group_means(
    values: npt.NDArray[np.float64], groups: npt.NDArray[np.intp], count: int
) -> npt.NDArray[np.float64]:
    """The mean of values [N] in each of `count` groups (each has at least one)."""
    return np.bincount(groups, weights=values, minlength=count) / np.bincount(
        groups, minlength=count
    )


def _translations(
    pairs: list[tuple[Points, Points]], config: TrackingConfig
) -> list[npt.NDArray[np.float64] | None]:
    """For each (older [3, N], newer [3, M]) pair of an object's points, the ground-plane
    translation [3] carrying older onto newer by a trimmed translation-only ICP from their
    centroids' difference; None when it does not fit, or when standing still fits nearly as
    well (a static object seen from a new place: its visible part slides, its centroid with it).
    Every pair at once: one KD-tree over all objects' newer points, shifted apart by LIFT."""
    if not pairs:
        return []
    # [N, 2] ground-plane points, row-major (what the KD-tree takes)
    olders = [
        np.ascontiguousarray(old[:2, :: -(-old.shape[1] // ICP_POINTS)].T) for old, _ in pairs
    ]
    newers = [
        np.ascontiguousarray(new[:2, :: -(-new.shape[1] // ICP_POINTS)].T) for _, new in pairs
    ]
    count = len(pairs)
    older_of = np.repeat(np.arange(count), [len(older) for older in olders])
    newer_of = np.repeat(np.arange(count), [len(newer) for newer in newers])
    flat_older, flat_newer = np.concatenate(olders), np.concatenate(newers)
    tree = _KD_TREE(flat_newer + np.column_stack([newer_of * LIFT, np.zeros(len(flat_newer))]))
    lift = older_of * LIFT
    centres = zip(olders, newers, strict=True)
    steps = np.array([new.mean(axis=0) - old.mean(axis=0) for old, new in centres], np.float64)

    def nearest(step: npt.NDArray[np.float64], bound: float) -> tuple[Any, Any]:
        """Distances and indices of the older points moved by their object's step."""
        moved = flat_older + step[older_of]
        moved[:, 0] += lift
        return tree.query(moved, distance_upper_bound=bound)

    fits = np.ones(count, dtype=bool)
    for trim in TRIMS:
        distance, index = nearest(steps, trim)
        close = np.flatnonzero(np.isfinite(distance))
        fits &= np.bincount(older_of[close], minlength=count) >= config.min_points
        residuals = flat_newer[index[close]] - (flat_older[close] + steps[older_of[close]])
        steps[fits] += _group_medians(residuals, older_of[close], count)[fits]
    moved = _group_means(np.minimum(nearest(steps, 0.5)[0], 0.5), older_of, count)
    standing = _group_means(np.minimum(nearest(0 * steps, 0.5)[0], 0.5), older_of, count)
    fits &= (moved <= config.fit) & (standing >= config.standing * moved)
    return [
        np.array([step[0], step[1], 0.0]) if fit else None
        for step, fit in zip(steps, fits, strict=True)
    ]


@functools.cache
def _subsampled(height: int, width: int, stride: int) -> npt.NDArray[np.intp]:
    """The flat pixel indices of every `stride`-th row and column of an image."""
    rows, columns = np.mgrid[0:height:stride, 0:width:stride]
    return (rows * width + columns).reshape(-1)


def _points(
    image: npt.NDArray[np.float32], xyz: npt.NDArray[np.float32], stride: int
) -> tuple[Points, npt.NDArray[np.intp]]:
    """The points [3, N] of every `stride`-th row and column's hit pixels of a range image
    [H, W] with pixel points [H, W, 3], and their flat pixel indices."""
    pixels = _subsampled(*image.shape, stride)
    pixels = pixels[image.reshape(-1).take(pixels) > 0]
    points = xyz.reshape(-1, 3).take(pixels, axis=0).astype(np.float32, copy=False)
    return np.ascontiguousarray(points.T), pixels


def find_movers(
    window: Window, geometry: SensorGeometry, config: TrackingConfig = TrackingConfig()
) -> list[Mover]:
    """The moving objects of a window with poses and pixel points (empty without them): found
    on every `stride`-th row and column, each then holding every pixel of its cells."""
    if window.poses is None or window.xyz is None or len(window.poses) < 2:
        return []
    to_newest = np.linalg.solve(window.poses[-1], window.poses[-2])  # previous -> newest frame
    newest, newest_pixels = _points(window.ranges[-1], window.xyz[-1], config.stride)
    previous, previous_pixels = _points(window.ranges[-2], window.xyz[-2], config.stride)
    if newest.shape[1] < config.min_points or previous.shape[1] < config.min_points:
        return []  # a blind or blocked sensor: nothing to track
    newest_count, margin = newest.shape[1], config.free_margin
    points = np.concatenate([newest, _moved(previous, to_newest)], axis=1)
    ground = _Ground.under(points)
    keep = ground.below(points, config.above_ground)
    keep &= points[0] * points[0] + points[1] * points[1] < config.reach**2
    kept = np.flatnonzero(keep)
    kept_newest = newest.take(kept[kept < newest_count], axis=1)
    # seen moving: where the other scan of the two saw through, or the window's oldest (a slow
    # walker's step is within the margin; four steps are not)
    to_oldest = np.linalg.solve(window.poses[0], window.poses[-1])  # newest -> oldest frame
    newest_moving = _seen_through(
        _moved(kept_newest, np.linalg.inv(to_newest)), window.ranges[-2], geometry, margin
    )
    if len(window.poses) > 2:
        newest_moving |= _seen_through(
            _moved(kept_newest, to_oldest), window.ranges[0], geometry, margin
        )
    kept_previous = points.take(kept[kept >= newest_count], axis=1)
    moving = np.concatenate(
        [newest_moving, _seen_through(kept_previous, window.ranges[-1], geometry, margin)]
    )  # of the kept points
    if not moving.any():
        return []
    cells = np.floor(points[:2].take(kept, axis=1) / config.cell).astype(np.intp)
    low = cells.min(axis=1)
    cells -= low[:, None]
    shape = (cells.max(axis=1) + 1).tolist()
    flat = cells[0] * shape[1] + cells[1]
    grid = np.zeros(shape[0] * shape[1], dtype=bool)
    grid[flat] = True
    labels, count = ndimage.label(grid.reshape(shape), structure=np.ones((3, 3), dtype=bool))
    object_of = labels.reshape(-1).take(flat)
    sizes = np.bincount(object_of, minlength=count + 1)
    seen = np.bincount(object_of, weights=moving, minlength=count + 1)
    newest_sizes = np.bincount(object_of, weights=kept < newest_count, minlength=count + 1)
    boxes = ndimage.find_objects(labels)  # one per label: ndimage.label numbers them 1..count
    extents = np.zeros(count + 1)
    for label, box in enumerate(boxes, start=1):
        extents[label] = math.hypot(*(span.stop - span.start for span in box)) * config.cell
    candidates = np.flatnonzero(
        (seen >= np.maximum(config.seen_moving, config.moving_share * sizes))
        & (extents <= config.max_extent)
        & (np.minimum(newest_sizes, sizes - newest_sizes) >= config.min_points)
    )
    candidates = candidates[candidates > 0]
    pairs = []
    for candidate in candidates:
        members = kept[object_of == candidate]
        older, newer = members[members >= newest_count], members[members < newest_count]
        pairs.append((points.take(older, axis=1), points.take(newer, axis=1)))
    steps: dict[int, npt.NDArray[np.float64]] = {}
    for candidate, step in zip(candidates, _translations(pairs, config), strict=True):
        if step is not None and config.min_step <= math.hypot(step[0], step[1]) <= config.max_step:
            steps[int(candidate)] = step
    if not steps:
        return []
    # every pixel (those the subsample skipped too) takes the mover whose cells hold its point,
    # or those of a fragment inside its bounding box grown by one cell (a face the roof's
    # skipped rows cut off); or, above the ground, a free cell of that box (the roof)
    starts = np.array([[span.start for span in box] for box in boxes])
    stops = np.array([[span.stop for span in box] for box in boxes])
    tracked = np.zeros_like(labels)
    rim = np.zeros_like(labels)
    for label in steps:
        grown = tuple(slice(max(span.start - 1, 0), span.stop + 1) for span in boxes[label - 1])
        low_corner = [span.start for span in grown]
        high_corner = [span.stop for span in grown]
        inside = np.all((starts >= low_corner) & (stops <= high_corner), axis=1)
        parts = [part for part in np.flatnonzero(inside) + 1 if part == label or part not in steps]
        region = tracked[grown]
        region[np.isin(labels[grown], parts) & (region == 0)] = label
        region = rim[grown]
        region[(labels[grown] == 0) & (region == 0)] = label
    grids = _MoverCells(tracked, rim, low, ground, config)
    found = grids.labels(points)  # the subsampled points' (all in the newest frame)
    newest_objects = grids.pixels(
        window.xyz[-1], np.eye(4), newest_pixels, found[:newest_count], window.ranges[-1] > 0
    )
    previous_objects = grids.pixels(
        window.xyz[-2], to_newest, previous_pixels, found[newest_count:], window.ranges[-2] > 0
    )
    return [
        Mover(newest_objects == label, previous_objects == label, step)
        for label, step in steps.items()
    ]


@dataclass(frozen=True)
class _MoverCells:
    """The movers' cells of the bird's-eye grid (offset by origin) and the free cells of their
    boxes that take a point only above the ground."""

    core: npt.NDArray[np.int32]
    rim: npt.NDArray[np.int32]
    origin: npt.NDArray[np.intp]
    ground: _Ground
    config: TrackingConfig

    def labels(self, points: Points) -> npt.NDArray[np.int32]:
        """The mover label of each of points [3, N] (newest frame), 0 outside the movers."""
        cells, inside = _flat_cells(points, self.config.cell, self.origin, self.core.shape)
        labels = np.where(inside, self.core.reshape(-1).take(cells), 0)
        rim = np.flatnonzero(inside & (labels == 0) & (self.rim.reshape(-1).take(cells) > 0))
        above = rim[self.ground.below(points.take(rim, axis=1), self.config.above_ground)]
        labels[above] = self.rim.reshape(-1).take(cells[above])
        return labels

    def pixels(
        self,
        xyz: npt.NDArray[np.float32],
        pose: npt.NDArray[np.float64],
        coarse_pixels: npt.NDArray[np.intp],
        coarse_labels: npt.NDArray[np.int32],
        hit: npt.NDArray[np.bool_],
    ) -> npt.NDArray[np.int32]:
        """[H, W]: the mover label of each hit pixel's point [H, W, 3] (through `pose` into the
        newest frame), 0 outside them, given those of the subsampled pixels (flat indices):
        looked up only in the stride x stride blocks around the subsampled pixels found."""
        height, width = hit.shape
        stride = self.config.stride
        coarse = np.zeros((-(-height // stride), -(-width // stride)), dtype=bool)
        found = coarse_pixels[coarse_labels > 0]
        coarse[found // width // stride, found % width // stride] = True
        near = _around(coarse, np.maximum)
        block = near.repeat(stride, axis=0).repeat(stride, axis=1)[:height, :width] & hit
        pixels = np.flatnonzero(block)
        objects = np.zeros(height * width, dtype=self.core.dtype)
        points = xyz.reshape(-1, 3).take(pixels, axis=0).astype(np.float32, copy=False).T
        objects[pixels] = self.labels(_moved(points, pose))
        return objects.reshape(height, width)
