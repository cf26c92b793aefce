"""Labels of a prediction carried from the newest observed scan: one network call per window.

The segmentation network labels the newest observed scan once (`Labeller.label_scan`: its own
points and remission, as lidar-bonnetal projects a true scan). Each predicted pixel then takes
the class probabilities of the newest scan's pixel its point comes from: the point (the
predicted range along the pixel centre's direction) of future step k is brought back into the
newest scan's frame by T^k, T the last step's ego-motion (the sensor moves on as the rigid-world
prior assumes), and projected into the newest range image as `range_image.project` projects;
without ego-motion (a window without poses) a pixel is its own source. Among the newest scan's
pixels within `NEIGHBOURS` of that pixel, the source is the one whose point (its range along
its centre) lies nearest the carried point: the projected pixel itself in most cases, its
neighbour where the point fell just across a pixel edge, the motion uncovered it, or the newest
scan saw a nearer surface there. A point with no observed pixel around it keeps the projected
pixel's probabilities, as does a pixel the prediction leaves empty (the same pixel). Classes,
ids and confidence are the most likely class of the carried probabilities where the prediction
keeps a point, 0 elsewhere, as `Labeller.label` gives them; the probabilities stay
channels-last.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import torch

from pcpnet_ros.baselines import last_motion
from pcpnet_ros.range_image import SensorGeometry
from pcpnet_ros.semantics.labelling import Labeller, Labelling, chosen_steps, most_likely

if TYPE_CHECKING:
    from pcpnet_ros.window import Window

__all__ = ["NEIGHBOURS", "carry_labels", "carry_window", "source_pixels", "step_motions"]

NEIGHBOURS = (1, 1)
"""Rows and columns on each side of a carried point's pixel among which the newest scan's
nearest point is its source: 3 x 3 pixels, chosen by measurement (README, Carried labels)."""


@lru_cache(maxsize=8)
def _centres(geometry: SensorGeometry) -> torch.Tensor:
    """Unit direction [3, H * W] of each pixel's centre (read-only by convention, cached)."""
    height, width = geometry.shape
    yaw = math.pi * (1.0 - 2.0 * (torch.arange(width, dtype=torch.float64) + 0.5) / width)
    elevation = (1.0 - (torch.arange(height, dtype=torch.float64) + 0.5) / height) * geometry.fov
    pitch = elevation - abs(geometry.fov_down)
    directions = torch.stack(
        [
            torch.cos(pitch)[:, None] * torch.cos(yaw)[None, :],
            torch.cos(pitch)[:, None] * torch.sin(yaw)[None, :],
            torch.sin(pitch)[:, None].expand(height, width),
        ]
    )
    return directions.to(torch.float32).reshape(3, -1)


@lru_cache(maxsize=8)
def _neighbourhoods(geometry: SensorGeometry, neighbours: tuple[int, int]) -> torch.Tensor:
    """[H * W, R, C]: the flat indices of the R x C pixels within `neighbours` (rows, columns
    on each side) of each pixel, columns wrapping around; H * W (a sentinel) beyond the top and
    bottom rows."""
    height, width = geometry.shape
    rows = torch.arange(height)[:, None] + torch.arange(-neighbours[0], neighbours[0] + 1)
    columns = torch.arange(width)[:, None] + torch.arange(-neighbours[1], neighbours[1] + 1)
    inside = ((rows >= 0) & (rows < height))[:, None, :, None]
    index = (rows * width)[:, None, :, None] + (columns % width)[None, :, None, :]  # [H, W, R, C]
    index = torch.where(inside, index, height * width)
    return index.reshape(height * width, *index.shape[2:])


def step_motions(motion: npt.NDArray[np.float64], steps: Sequence[int]) -> npt.NDArray[np.float64]:
    """[S, 4, 4]: T^(k + 1) for each step k (0-based), mapping points of future frame k + 1 into
    the newest scan's frame, T the last step's motion (baselines.last_motion)."""
    return np.stack([np.linalg.matrix_power(motion, step + 1) for step in steps])


def source_pixels(
    ranges: npt.NDArray[np.float32],
    newest_range: npt.NDArray[np.float32],
    geometry: SensorGeometry,
    transforms: npt.NDArray[np.float64] | None = None,
    neighbours: tuple[int, int] = NEIGHBOURS,
) -> torch.Tensor:
    """For each pixel of range images [S, H, W] the flat index [S, H * W] of the newest scan's
    pixel (range image [H, W], -1 empty) it comes from: its point seen through transforms
    [S, 4, 4] (None: identity) and projected, then among the pixels within `neighbours` (rows,
    columns on each side) the one whose point is nearest; the projected pixel where none has a
    point, and the pixel itself where the prediction has no point."""
    height, width = geometry.shape
    depth = torch.from_numpy(np.ascontiguousarray(ranges, dtype=np.float32))
    depth = depth.reshape(len(ranges), -1)
    pixels = torch.arange(height * width)
    if transforms is None:
        distance, sine = depth, _centres(geometry)[2].expand_as(depth)  # sin(pitch)
        row = (pixels // width).to(torch.float32).add_(0.5).expand_as(depth)
        column = (pixels % width).to(torch.float32).add_(0.5).expand_as(depth)
    else:
        matrices = torch.from_numpy(transforms.astype(np.float32))
        points = depth[:, None] * _centres(geometry)[None]  # [S, 3, H * W]
        moved = torch.matmul(matrices[:, :3, :3], points) + matrices[:, :3, 3:]
        x, y, z = moved.unbind(1)
        distance = (x * x + y * y + z * z).sqrt_()
        column = torch.atan2(y, x).mul_(-0.5 / math.pi).add_(0.5).mul_(width)
        sine = torch.where(distance > 0, z / distance, 0.0).clamp_(-1.0, 1.0)
        row = torch.asin(sine).add_(abs(geometry.fov_down)).mul_(-height / geometry.fov)
        row.add_(height)
    # clamp(floor(v), 0, size - 1), as the projection picks a point's pixel
    rows = row.clamp(0, height - 1).floor_()
    columns = column.clamp(0, width - 1).floor_()
    flat = (rows * width + columns).to(torch.int64).reshape(-1)
    # squared distance to each neighbour's point: range apart, and the angles apart (from the
    # point to the neighbour's centre) times the range
    newest = torch.from_numpy(np.ascontiguousarray(newest_range, dtype=np.float32)).reshape(-1)
    observed = torch.cat([torch.where(newest > 0, newest, math.inf), torch.tensor([math.inf])])
    around = _neighbourhoods(geometry, neighbours)  # [H * W, R, C]
    error = observed[around].index_select(0, flat).sub_(distance.reshape(-1, 1, 1)).square_()
    pitch_scale = (distance * (geometry.fov / height)).reshape(-1, 1)
    yaw_scale = (distance * (1 - sine * sine).sqrt_() * (2 * math.pi / width)).reshape(-1, 1)
    row_offsets = torch.arange(-neighbours[0], neighbours[0] + 1, dtype=torch.float32)
    column_offsets = torch.arange(-neighbours[1], neighbours[1] + 1, dtype=torch.float32)
    apart = (rows - row).add_(0.5).reshape(-1, 1) + row_offsets
    error.add_(apart.mul_(pitch_scale).square_()[:, :, None])
    apart = (columns - column).add_(0.5).reshape(-1, 1) + column_offsets
    error.add_(apart.mul_(yaw_scale).square_()[:, None, :])
    best, nearest = error.reshape(len(flat), -1).min(dim=1)
    count = around[0].numel()
    chosen = around.reshape(-1)[flat * count + nearest]
    source = torch.where(torch.isfinite(best), chosen, flat)
    return torch.where(depth > 0, source.reshape(depth.shape), pixels)


def carry_labels(
    observed: Labelling,
    newest_range: npt.NDArray[np.float32],
    ranges: npt.NDArray[np.float32],
    steps: Sequence[int] | None,
    geometry: SensorGeometry,
    class_ids: npt.NDArray[np.uint16],
    motion: npt.NDArray[np.float64] | None = None,
) -> Labelling:
    """The Labelling of `steps` (0-based; default all) of predicted range images [F, H, W] (-1
    where empty) carried from `observed`, the one-step Labelling of the newest scan (range image
    `newest_range`), along the last step's ego-motion `motion` [4, 4] (None: identity);
    `class_ids` is each class's raw SemanticKITTI id."""
    start = time.perf_counter()
    chosen = chosen_steps(steps, len(ranges))
    selected = np.asarray(ranges[list(chosen)], dtype=np.float32)
    transforms = None if motion is None else step_motions(motion, chosen)
    source = source_pixels(selected, newest_range, geometry, transforms).numpy()
    classes_count = observed.probabilities.shape[1]
    per_pixel = observed.probabilities[0].transpose(1, 2, 0).reshape(-1, classes_count)
    carried = np.take(per_pixel, source, axis=0)  # [S, H * W, C]: channels-last
    probabilities = carried.reshape(len(chosen), *geometry.shape, classes_count)
    best, index = most_likely(observed.probabilities)
    kept = selected > 0
    confidence = np.take(best.reshape(-1), source).reshape(selected.shape) * kept
    classes = np.take(index.reshape(-1), source).reshape(selected.shape) * kept
    return Labelling(
        steps=chosen,
        probabilities=probabilities.transpose(0, 3, 1, 2),
        classes=classes.astype(np.uint16, copy=False),
        ids=np.take(class_ids, classes),
        confidence=confidence.astype(np.float32, copy=False),
        seconds=observed.seconds + time.perf_counter() - start,
        network_seconds=observed.network_seconds,
    )


def carry_window(
    labeller: Labeller,
    window: Window,
    ranges: npt.NDArray[np.float32],
    steps: Sequence[int] | None = None,
) -> Labelling:
    """`carry_labels` of predicted range images [F, H, W] made from `window`: its newest scan
    labelled once (its pixel points and remission where the window has them), carried along
    the last motion of its poses (identity without)."""
    newest = window.ranges[-1]
    xyz = None if window.xyz is None else window.xyz[-1]
    observed = labeller.label_scan(newest, xyz, window.remission)
    poses = window.poses
    motion = None if poses is None or len(poses) < 2 else last_motion(poses)
    return carry_labels(
        observed, newest, ranges, steps, labeller.geometry, labeller.class_ids, motion
    )
