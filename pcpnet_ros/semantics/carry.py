"""Labels of a prediction carried from the newest observed scan: one network call per window.

The segmentation network labels the newest observed scan once (`Labeller.label_scan`: its own
points and remission, as lidar-bonnetal projects a true scan). Each predicted pixel then takes
the class probabilities of the newest scan's pixel its point comes from: the point (the
predicted range along the pixel centre's direction) of future step k is brought back into the
newest scan's frame by T^k, T the last step's ego-motion (the sensor moves on as the rigid-world
prior assumes), and projected into the newest range image as `range_image.project` projects;
without ego-motion a pixel is its own source. Around that pixel, the newest scan's pixel whose
range is nearest the point's depth is the source (a pixel the motion uncovered, or one whose
point the newest scan saw behind a nearer one, takes its neighbour that saw the surface),
which `NEIGHBOURS` bounds; a point with no observed pixel around it keeps the pixel's own
probabilities. Classes, ids and confidence are the most likely class of the carried
probabilities where the prediction keeps a point, 0 elsewhere, as `Labeller.label` gives them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import replace
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
import torch

from pcpnet_ros.baselines import last_motion
from pcpnet_ros.range_image import SensorGeometry
from pcpnet_ros.semantics.labelling import Labeller, Labelling, most_likely

if TYPE_CHECKING:
    from pcpnet_ros.pipeline import Window

__all__ = [
    "NEIGHBOURS",
    "carry_labels",
    "carry_window",
    "pixel_centres",
    "source_pixels",
    "step_motions",
]

NEIGHBOURS = (1, 3)
"""Rows and columns around a carried point's pixel among which the newest scan's pixel of the
nearest range is its source."""


@lru_cache(maxsize=8)
def _centres(geometry: SensorGeometry) -> torch.Tensor:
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


def pixel_centres(geometry: SensorGeometry) -> torch.Tensor:
    """Unit direction [3, H * W] of each pixel's centre (cached; not to be written)."""
    return _centres(geometry)


def step_motions(motion: npt.NDArray[np.float64], steps: Sequence[int]) -> npt.NDArray[np.float64]:
    """[S, 4, 4]: T^(k + 1) for each step k (0-based), mapping points of future frame k + 1 into
    the newest scan's frame, T the last step's motion (baselines.last_motion)."""
    return np.stack([np.linalg.matrix_power(motion, step + 1) for step in steps])


def _offsets(neighbours: tuple[int, int]) -> list[tuple[int, int]]:
    """The (row, column) offsets within `neighbours`, nearest first (the pixel itself first)."""
    return sorted(
        (
            (dr, dc)
            for dr in range(-neighbours[0], neighbours[0] + 1)
            for dc in range(-neighbours[1], neighbours[1] + 1)
        ),
        key=lambda offset: (abs(offset[0]) + abs(offset[1]), offset),
    )


@lru_cache(maxsize=8)
def _neighbourhoods(geometry: SensorGeometry, neighbours: tuple[int, int]) -> torch.Tensor:
    """[H * W, K]: the flat indices of each pixel's K neighbours at `_offsets` (columns wrap
    around); H * W (a sentinel) beyond the top and bottom rows."""
    height, width = geometry.shape
    offsets = torch.tensor(_offsets(neighbours))
    rows = torch.arange(height)[:, None, None] + offsets[:, 0]
    columns = (torch.arange(width)[None, :, None] + offsets[:, 1]) % width
    inside = (rows >= 0) & (rows < height)
    index = torch.where(inside, rows * width + columns, height * width)
    return index.reshape(height * width, len(offsets))


def source_pixels(
    ranges: npt.NDArray[np.float32],
    newest_range: npt.NDArray[np.float32],
    geometry: SensorGeometry,
    transforms: npt.NDArray[np.float64] | None = None,
    neighbours: tuple[int, int] = NEIGHBOURS,
    fill_only: bool = False,
    metric: str = "point",
) -> torch.Tensor:
    """For each pixel of range images [S, H, W] the flat index [S, H * W] of the newest scan's
    pixel (range image [H, W], -1 empty) it comes from: its point seen through transforms
    [S, 4, 4] (None: identity) and projected, then among the pixels within `neighbours` (rows,
    columns) around the one whose point (its range along its centre) is nearest; the projected
    pixel where none has a point, and the pixel itself where the prediction has no point."""
    height, width = geometry.shape
    depth = torch.from_numpy(np.ascontiguousarray(ranges, dtype=np.float32))
    depth = depth.reshape(len(ranges), -1)
    pixels = torch.arange(height * width)
    if transforms is None:
        distance = depth
        row = (pixels // width).to(torch.float32).add_(0.5).expand_as(depth)
        column = (pixels % width).to(torch.float32).add_(0.5).expand_as(depth)
        sine = pixel_centres(geometry)[2].expand_as(depth)  # sin(pitch)
    else:
        matrices = torch.from_numpy(transforms.astype(np.float32))
        points = depth[:, None] * pixel_centres(geometry)[None]  # [S, 3, H * W]
        moved = torch.matmul(matrices[:, :3, :3], points) + matrices[:, :3, 3:]
        x, y, z = moved.unbind(1)
        distance = (x * x + y * y + z * z).sqrt_()
        column = torch.atan2(y, x).mul_(-0.5 / math.pi).add_(0.5).mul_(width)
        sine = torch.where(distance > 0, z / distance, 0.0).clamp_(-1.0, 1.0)
        row = torch.asin(sine).add_(abs(geometry.fov_down)).mul_(-height / geometry.fov)
        row.add_(height)
    rows = row.clamp(0, height - 1).floor_()
    columns = column.clamp(0, width - 1).floor_()
    flat = (rows * width + columns).to(torch.int64).reshape(-1)
    newest = torch.from_numpy(np.ascontiguousarray(newest_range, dtype=np.float32)).reshape(-1)
    observed = torch.cat([torch.where(newest > 0, newest, math.inf), torch.tensor([math.inf])])
    around = _neighbourhoods(geometry, neighbours)  # [H * W, K]
    error = observed[around].index_select(0, flat).sub_(distance.reshape(-1, 1))
    if metric == "range":
        error.abs_()
    else:
        offsets = torch.tensor(_offsets(neighbours), dtype=torch.float32)
        error.square_()
        row_scale = (distance * (geometry.fov / height)).reshape(-1, 1)
        column_scale = distance * (1 - sine * sine).sqrt_() * (2 * math.pi / width)
        column_scale = column_scale.reshape(-1, 1)
        apart = (rows - row).add_(0.5).reshape(-1, 1) + offsets[:, 0]
        apart.mul_(row_scale)
        error.addcmul_(apart, apart)
        apart = (columns - column).add_(0.5).reshape(-1, 1) + offsets[:, 1]
        apart.mul_(column_scale)
        error.addcmul_(apart, apart)
    if fill_only:
        error[:, 0] = torch.where(torch.isfinite(error[:, 0]), -1.0, error[:, 0])
    best, nearest = error.min(dim=1)
    chosen = around.reshape(-1)[flat * around.shape[1] + nearest]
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
    chosen = tuple(sorted(set(range(len(ranges)) if steps is None else steps)))
    if not chosen or not all(0 <= step < len(ranges) for step in chosen):
        raise ValueError(f"steps must be non-empty and within 0..{len(ranges) - 1}: {steps}")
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
    start = time.perf_counter()
    newest = window.ranges[-1]
    xyz = None if window.xyz is None else window.xyz[-1]
    observed = labeller.label_scan(newest, xyz, window.remission)
    poses = window.poses
    motion = None if poses is None or len(poses) < 2 else last_motion(poses)
    labelling = carry_labels(
        observed, newest, ranges, steps, labeller.geometry, labeller.class_ids, motion
    )
    return replace(labelling, seconds=time.perf_counter() - start)
