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

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from scipy import ndimage
from scipy.spatial import cKDTree

from pcpnet_ros.range_image import SensorGeometry
from pcpnet_ros.window import Window

__all__ = ["TRACKING_VERSION", "Mover", "TrackingConfig", "find_movers"]

Points = npt.NDArray[np.float32]

TRACKING_VERSION = 4
"""Bumped whenever the movers found change (training caches hold moving-world priors)."""

ICP_POINTS = 400
"""The ICP of an object runs on at most about this many of its points per scan (evenly strided)."""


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
    """points [N, 3] through the 4 x 4 transform pose."""
    rotation, translation = pose[:3, :3].astype(np.float32), pose[:3, 3].astype(np.float32)
    return points @ rotation.T + translation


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
    """Which of points [N, 3] (in the other scan's sensor frame) that scan's beams passed
    beyond: its range exceeds theirs by margin (+1 %) on all the hit pixels of the 3 x 3 around
    them (an empty pixel is no evidence either way: the beam may have been lost; a slow
    pedestrian's fresh sliver is a few pixels wide, and a dropout beside it must not hide it).
    Points outside the vertical field of view are not seen; pixels as the prior projects them."""
    height, width = geometry.shape
    known = np.where(other_range > 0, other_range, np.float32(np.inf))
    nearest = _around(known, np.minimum)
    x, y, z = torch.from_numpy(np.ascontiguousarray(points.T))  # torch's vectorised atan2, asin
    depth = torch.sqrt(x * x + y * y + z * z)
    column = torch.atan2(y, x).mul_(-0.5 * width / math.pi).add_(0.5 * width)
    row = torch.asin((z / depth.clamp(min=1e-6)).clamp_(-1.0, 1.0))
    row.add_(abs(geometry.fov_down)).mul_(-height / geometry.fov).add_(height)
    in_view = ((row >= 0) & (row < height)).numpy()
    rows = row.clamp_(0, height - 1).to(torch.int64).numpy()
    columns = column.clamp_(0, width - 1).to(torch.int64).numpy()
    nearby = nearest[rows, columns]
    return in_view & (nearby > depth.numpy() * 1.01 + margin) & np.isfinite(nearby)


@dataclass(frozen=True)
class _Ground:
    """The height of the ground: the lowest point of the 2 m bird's-eye cells around each cell
    (found among every 4th point: the road is dense)."""

    lowest: npt.NDArray[np.float32]
    origin: npt.NDArray[np.intp]

    @classmethod
    def under(cls, points: Points) -> _Ground:
        """The ground under points [N, 3] (sensor frame)."""
        flat = points[:, :2]
        origin = np.floor(flat.min(axis=0) * 0.5).astype(np.intp)  # floor is monotonic
        shape = tuple(np.floor(flat.max(axis=0) * 0.5).astype(np.intp) - origin + 1)
        cells = np.floor(points[::4, :2] * 0.5).astype(np.intp) - origin
        lowest = np.full(shape, np.inf, dtype=np.float32)
        np.minimum.at(lowest, (cells[:, 0], cells[:, 1]), points[::4, 2])
        return cls(_around(lowest, np.minimum, wrap_columns=False), origin)

    def below(self, points: Points, clearance: float) -> npt.NDArray[np.bool_]:
        """Which of points [N, 3] are more than clearance above it (none outside its cells)."""
        cells = np.floor(points[:, :2] * 0.5).astype(np.intp)
        cells -= self.origin
        inside = _within(cells, self.lowest.shape)
        above = np.zeros(len(points), dtype=bool)
        height = self.lowest[cells[inside, 0], cells[inside, 1]]
        above[inside] = points[inside, 2] > height + clearance
        return above


def _within(cells: npt.NDArray[np.intp], shape: tuple[int, ...]) -> npt.NDArray[np.bool_]:
    """Which grid cells [N, 2] lie inside a grid of that shape."""
    rows, columns = cells[:, 0], cells[:, 1]
    return (rows >= 0) & (rows < shape[0]) & (columns >= 0) & (columns < shape[1])


def _spread(tree: cKDTree, points: npt.NDArray[np.float32], step: npt.NDArray[np.float64]) -> float:
    """Mean distance (at most 0.5 m) from ground-plane points [N, 2] moved by `step` to the
    nearest of the tree's."""
    distance, _ = tree.query(points + step, distance_upper_bound=0.5)
    return float(np.minimum(distance, 0.5).mean())


def _translation(
    older: Points, newer: Points, config: TrackingConfig
) -> npt.NDArray[np.float64] | None:
    """The ground-plane translation [3] carrying older [N, 3] onto newer [M, 3] points by a
    trimmed translation-only ICP from their centroids' difference; None when it does not fit,
    or when standing still fits nearly as well (a static object seen from a new place: its
    visible part slides, its centroid with it)."""
    flat_older = older[:: -(-len(older) // ICP_POINTS), :2]
    flat_newer = newer[:: -(-len(newer) // ICP_POINTS), :2]
    tree = cKDTree(flat_newer)
    step = (flat_newer.mean(axis=0) - flat_older.mean(axis=0)).astype(np.float64)
    for trim in (1.0, 0.6, 0.4, 0.3, 0.3, 0.3):
        distance, nearest = tree.query(flat_older + step, distance_upper_bound=trim)
        close = np.isfinite(distance)
        if close.sum() < config.min_points:
            return None
        step += np.median(flat_newer[nearest[close]] - (flat_older[close] + step), axis=0)
    moved, standing = _spread(tree, flat_older, step), _spread(tree, flat_older, np.zeros(2))
    if moved > config.fit or standing < config.standing * moved:
        return None
    return np.array([step[0], step[1], 0.0])


def _points(
    image: npt.NDArray[np.float32], xyz: npt.NDArray[np.float32], stride: int
) -> tuple[Points, npt.NDArray[np.intp]]:
    """The points [N, 3] of every `stride`-th row and column's hit pixels of a range image
    [H, W] with pixel points [H, W, 3], and their flat pixel indices."""
    rows, columns = np.mgrid[0 : image.shape[0] : stride, 0 : image.shape[1] : stride]
    pixels = (rows * image.shape[1] + columns).reshape(-1)
    pixels = pixels[image.reshape(-1)[pixels] > 0]
    return xyz.reshape(-1, 3)[pixels].astype(np.float32, copy=False), pixels


def find_movers(
    window: Window, geometry: SensorGeometry, config: TrackingConfig = TrackingConfig()
) -> list[Mover]:
    """The moving objects of a window with poses and pixel points (empty without them): found
    on every `stride`-th row and column, each then holding every pixel of its cells."""
    if window.poses is None or window.xyz is None or len(window.poses) < 2:
        return []
    to_newest = np.linalg.solve(window.poses[-1], window.poses[-2])  # previous -> newest frame
    newest, newest_pixels = _points(window.ranges[-1], window.xyz[-1], config.stride)
    previous_own, previous_pixels = _points(window.ranges[-2], window.xyz[-2], config.stride)
    if len(newest) < config.min_points or len(previous_own) < config.min_points:
        return []  # a blind or blocked sensor: nothing to track
    previous = _moved(previous_own, to_newest)
    # seen moving: where the other scan of the two saw through, or the window's oldest (a slow
    # walker's step is within the margin; four steps are not)
    to_oldest = np.linalg.solve(window.poses[0], window.poses[-1])  # newest -> oldest frame
    newest_moving = _seen_through(
        _moved(newest, np.linalg.inv(to_newest)), window.ranges[-2], geometry, config.free_margin
    )
    if len(window.poses) > 2:
        newest_moving |= _seen_through(
            _moved(newest, to_oldest), window.ranges[0], geometry, config.free_margin
        )
    moving = np.concatenate(
        [newest_moving, _seen_through(previous, window.ranges[-1], geometry, config.free_margin)]
    )
    points = np.concatenate([newest, previous])
    ground = _Ground.under(points)
    keep = ground.below(points, config.above_ground)
    keep &= np.hypot(points[:, 0], points[:, 1]) < config.reach
    if not (keep & moving).any():
        return []
    kept = np.flatnonzero(keep)
    cells = np.floor(points[kept, :2] / config.cell).astype(np.intp)
    low = cells.min(axis=0)
    cells -= low
    grid = np.zeros(tuple(cells.max(axis=0) + 1), dtype=bool)
    grid[cells[:, 0], cells[:, 1]] = True
    labels, count = ndimage.label(grid, structure=np.ones((3, 3), dtype=bool))
    object_of = labels[cells[:, 0], cells[:, 1]]
    sizes = np.bincount(object_of, minlength=count + 1)
    seen = np.bincount(object_of, weights=moving[kept], minlength=count + 1)
    newest_sizes = np.bincount(object_of, weights=kept < len(newest), minlength=count + 1)
    boxes = ndimage.find_objects(labels)  # one per label: ndimage.label numbers them 1..count
    extents = np.zeros(count + 1)
    for label, box in enumerate(boxes, start=1):
        extents[label] = math.hypot(*(span.stop - span.start for span in box)) * config.cell
    candidates = np.flatnonzero(
        (seen >= np.maximum(config.seen_moving, config.moving_share * sizes))
        & (extents <= config.max_extent)
        & (np.minimum(newest_sizes, sizes - newest_sizes) >= config.min_points)
    )
    steps: dict[int, npt.NDArray[np.float64]] = {}
    for label in candidates[candidates > 0]:
        members = kept[object_of == label]
        older, newer = members[members >= len(newest)], members[members < len(newest)]
        step = _translation(points[older], points[newer], config)
        if step is not None and config.min_step <= math.hypot(step[0], step[1]) <= config.max_step:
            steps[int(label)] = step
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
        window.xyz[-1], np.eye(4), newest_pixels, found[: len(newest)], window.ranges[-1] > 0
    )
    previous_objects = grids.pixels(
        window.xyz[-2], to_newest, previous_pixels, found[len(newest) :], window.ranges[-2] > 0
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
        """The mover label of each of points [N, 3] (newest frame), 0 outside the movers."""
        cells = np.floor(points[:, :2] / self.config.cell).astype(np.intp)
        cells -= self.origin
        inside = np.flatnonzero(_within(cells, self.core.shape))
        rows, columns = cells[inside, 0], cells[inside, 1]
        labels = self.core[rows, columns]
        rim = self.rim[rows, columns]
        at_rim = np.flatnonzero(rim)
        at_rim = at_rim[self.ground.below(points[inside[at_rim]], self.config.above_ground)]
        labels[at_rim] = rim[at_rim]
        found = np.zeros(len(points), dtype=self.core.dtype)
        found[inside] = labels
        return found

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
        points = _moved(xyz.reshape(-1, 3)[pixels].astype(np.float32, copy=False), pose)
        objects[pixels] = self.labels(points)
        return objects.reshape(height, width)
