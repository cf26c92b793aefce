"""Range images of batches of scans with torch, on the points' device (a GPU's for training or
inference on one): `project_batch` gives exactly `range_image.project`'s ranges, pixel edges
decided by the same float64 arc tangent of basic operations (angles)."""

from __future__ import annotations

import math

import torch

from pcpnet_ros.angles import PI_4, PI_4_LOW, atan_small
from pcpnet_ros.range_image import (
    EDGE_MARGIN,
    EMPTY,
    KITTI_HDL64,
    RangeImageError,
    SensorGeometry,
)

__all__ = ["atan2_torch", "project_batch"]


def atan2_torch(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """`atan2` for tensors, in float64 on their device, with the same bits."""
    y, x = y.to(torch.float64), x.to(torch.float64)
    ax, ay = x.abs(), y.abs()
    high, low = torch.maximum(ax, ay), torch.minimum(ax, ay)
    ratio = low / torch.where(high > 0, high, torch.ones_like(high))
    above = ratio > 0.66
    angle = atan_small(torch.where(above, (ratio - 1.0) / (ratio + 1.0), ratio))
    angle = torch.where(above, (angle + PI_4_LOW) + PI_4, angle)
    angle = torch.where(ay > ax, math.pi / 2 - angle, angle)
    angle = torch.where(torch.signbit(x), math.pi - angle, angle)
    return torch.where(torch.signbit(y), -angle, angle)


def _near_edge_torch(coordinate: torch.Tensor, size: int) -> torch.Tensor:
    """`_near_edge` for tensors (NaN coordinates are not near)."""
    return (coordinate - torch.round(coordinate)).abs() < EDGE_MARGIN * size


def _exact_coordinates_torch(
    xyz: torch.Tensor, geometry: SensorGeometry
) -> tuple[torch.Tensor, torch.Tensor]:
    """`_exact_column` and `_exact_row` of points [M, 3] on their device, with the same bits."""
    x, y, z = xyz.to(torch.float64).unbind(-1)
    yaw = -atan2_torch(y, x)
    pitch = atan2_torch(z, torch.sqrt(x * x + y * y))
    column = 0.5 * (yaw / math.pi + 1.0) * geometry.width
    row = (1.0 - (pitch + abs(geometry.fov_down)) / geometry.fov) * geometry.height
    return column, row


def project_batch(
    points: torch.Tensor, geometry: SensorGeometry = KITTI_HDL64, counts: torch.Tensor | None = None
) -> torch.Tensor:
    """Range images [B, H, W] (-1 empty) of a batch of scans, with torch on the points' device.

    points is [B, N, >=3]; counts [B], if given, is the number of real points of each scan (the rest
    is padding). Equal to `project`: the same float32 depth, and pixels floored from the same
    float64 coordinates (torch's float32 atan2 / asin decide only away from pixel edges).
    """
    if points.dim() != 3 or points.shape[-1] < 3:
        raise RangeImageError(f"points must be a [B, N, >=3] tensor, got {tuple(points.shape)}")
    batch, length = points.shape[:2]
    xyz = points[..., :3].to(torch.float32)
    squared = xyz[..., 0] * xyz[..., 0] + xyz[..., 1] * xyz[..., 1] + xyz[..., 2] * xyz[..., 2]
    # torch's CPU float32 sqrt is not correctly rounded; via float64 it is, as numpy's is.
    depth = torch.sqrt(squared.double()).float()
    keep = torch.isfinite(depth) & (depth > 0)
    if counts is not None:
        keep &= torch.arange(length, device=points.device)[None, :] < counts[:, None]
    safe_depth = torch.where(keep, depth, torch.ones_like(depth))
    yaw = -torch.atan2(xyz[..., 1], xyz[..., 0])
    pitch = torch.asin(torch.nan_to_num(xyz[..., 2]) / safe_depth)
    column = 0.5 * (yaw / math.pi + 1.0) * geometry.width
    row = (1.0 - (pitch + abs(geometry.fov_down)) / geometry.fov) * geometry.height
    edge = (
        keep & (_near_edge_torch(column, geometry.width) | _near_edge_torch(row, geometry.height))
    ).nonzero(as_tuple=True)
    exact_column, exact_row = _exact_coordinates_torch(xyz[edge], geometry)
    column[edge], row[edge] = exact_column.floor().float(), exact_row.floor().float()
    columns = torch.nan_to_num(torch.floor(column)).clamp(0, geometry.width - 1).long()
    rows = torch.nan_to_num(torch.floor(row)).clamp(0, geometry.height - 1).long()
    pixels = geometry.height * geometry.width
    flat = (
        rows * geometry.width
        + columns
        + torch.arange(batch, device=points.device)[:, None] * pixels
    )
    values = torch.where(keep, depth, torch.full_like(depth, math.inf))
    nearest = torch.full((batch * pixels,), math.inf, dtype=torch.float32, device=points.device)
    nearest.scatter_reduce_(0, flat.reshape(-1), values.reshape(-1), reduce="amin")
    nearest = torch.where(torch.isinf(nearest), torch.full_like(nearest, EMPTY), nearest)
    return nearest.reshape(batch, geometry.height, geometry.width)
