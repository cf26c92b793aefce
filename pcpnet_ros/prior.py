"""The rigid-world prior a conditioned model predicts around: the window's newest scans brought
into the newest sensor frame by their poses, seen from the sensor after the last step's motion
repeats k = 1..F times (nearest point wins), the holes the motion opened filled as the rigid
world baseline fills them (`baselines.fill_holes`), so an untrained network is that baseline.

It is `baselines.rigid_world` computed from the window's pixel points instead of the raw scans,
rendered for all F steps at once (one scatter-min, float32 angles without the projection's
pixel-edge recomputation: a prior, not a measurement), so the node, `evaluate` and
`train` share it at the cost of a few projections.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from pcpnet_ros.baselines import fill_holes
from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.pipeline import Window
from pcpnet_ros.range_image import EMPTY, SensorGeometry

__all__ = ["PRIORS", "PRIOR_SCANS", "PRIOR_VERSION", "PriorError", "render_ranges", "rigid_prior"]

PRIOR_VERSION = 2
"""Bumped whenever the prior's images change (training caches hold them)."""

PRIORS = ("rigid_world",)
"""The priors a conditioned model can name in its config."""

PRIOR_SCANS = 2
"""How many of the newest scans the prior moves: two beat one and three on the real window and
on simulated drives (README, Evaluation)."""


class PriorError(PcpnetError, ValueError):
    """A window the prior cannot be made from (no poses or pixel points: no ego-motion)."""


def render_ranges(
    points: npt.NDArray[np.float32], transforms: npt.NDArray[np.float64], geometry: SensorGeometry
) -> npt.NDArray[np.float32]:
    """Range images [F, H, W] (EMPTY where no point) of points [N, 3] seen through each of the
    transforms [F, 4, 4] (points_k = T_k @ points), the nearest point winning each pixel."""
    height, width = geometry.shape
    steps = len(transforms)
    rotation = transforms[:, :3, :3].astype(np.float32)
    translation = transforms[:, :3, 3].astype(np.float32)
    px, py, pz = (np.ascontiguousarray(points[:, axis]) for axis in range(3))
    x, y, z = (
        rotation[:, axis, 0, None] * px
        + rotation[:, axis, 1, None] * py
        + rotation[:, axis, 2, None] * pz
        + translation[:, axis, None]
        for axis in range(3)
    )
    depth = np.sqrt(x * x + y * y + z * z)
    column = np.arctan2(y, x)
    column *= np.float32(-0.5 / math.pi)
    column += np.float32(0.5)
    column *= np.float32(width)
    row = np.divide(z, depth, out=np.zeros_like(z), where=depth > 0)
    np.arcsin(np.clip(row, -1.0, 1.0, out=row), out=row)
    row += np.float32(abs(geometry.fov_down))
    row *= np.float32(-height / geometry.fov)
    row += np.float32(height)
    # clamp(floor(v), 0, size - 1): truncation equals floor once negatives are clamped to 0
    pixel = np.empty(row.shape, dtype=np.int32)
    np.clip(row, 0, height - 1, out=pixel, casting="unsafe")
    pixel *= width
    column_index = np.empty(column.shape, dtype=np.int32)
    np.clip(column, 0, width - 1, out=column_index, casting="unsafe")
    pixel += column_index
    pixel += (np.arange(steps, dtype=np.int32) * (height * width))[:, None]
    nearest = np.full(steps * height * width, np.inf, dtype=np.float32)
    np.minimum.at(nearest, pixel.reshape(-1), depth.reshape(-1))
    nearest[np.isinf(nearest)] = EMPTY
    return nearest.reshape(steps, height, width)


def _motions(poses: npt.NDArray[np.float64], steps: int) -> npt.NDArray[np.float64]:
    """[F, 4, 4]: inv(T)^k for k = 1..F, T the last step's motion inv(pose_{t-1}) @ pose_t."""
    inverse = np.linalg.inv(np.linalg.solve(poses[-2], poses[-1]))
    transforms = np.empty((steps, 4, 4))
    transform = np.eye(4)
    for k in range(steps):
        transform = inverse @ transform
        transforms[k] = transform
    return transforms


def rigid_prior(
    window: Window, future_steps: int, geometry: SensorGeometry, scans: int = PRIOR_SCANS
) -> npt.NDArray[np.float32]:
    """The prior range images [F, H, W] (EMPTY where empty) of a window with poses and pixel
    points; PriorError when it has none (a stream without ego-motion)."""
    if window.poses is None or window.xyz is None:
        raise PriorError(
            "the rigid-world prior needs the poses of the window's scans (ego-motion: odometry "
            "or a source with poses); this window has none"
        )
    if len(window.poses) < 2 or not 1 <= scans <= len(window.poses):
        raise PriorError(f"need >= 2 poses and 1 <= scans <= {len(window.poses)}, got {scans}")
    newest = window.poses[-1]
    clouds = []
    for image, points, pose in zip(
        window.ranges[-scans:], window.xyz[-scans:], window.poses[-scans:], strict=True
    ):
        xyz = points[image > 0].astype(np.float64)
        relative = np.linalg.solve(newest, pose)  # this scan's frame -> the newest scan's
        clouds.append(xyz @ relative[:3, :3].T + relative[:3, 3])
    cloud = np.concatenate(clouds).astype(np.float32)
    images = render_ranges(cloud, _motions(window.poses, future_steps), geometry)
    fill_holes(images, window.ranges[-1])
    return images
