"""Points within float32 rounding of a pixel edge, and the pixels they may land in: the only
places where a float32 projection (the reference implementation's, on whatever CPU it ran) may
differ from range_image.project, which floors the exact (float64) coordinates."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from pcpnet_ros.range_image import SensorGeometry

EDGE_TOLERANCE = 2.0**-21
"""Of the image's width (height): 8 float32 ulps of a coordinate in [0, 1) before it is scaled to
pixels, beyond what a float32 atan2 / asin chain is off by on any CPU."""


def exact_coordinates(
    points: npt.NDArray[np.float32], geometry: SensorGeometry
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Column and row coordinates [N] in float64 with numpy's own functions (last-bit
    differences between CPUs are far below EDGE_TOLERANCE)."""
    x, y, z = (points[:, axis].astype(np.float64) for axis in range(3))
    depth = np.sqrt(x * x + y * y + z * z)
    column = 0.5 * (-np.arctan2(y, x) / math.pi + 1.0) * geometry.width
    row = (1.0 - (np.arcsin(z / depth) + abs(geometry.fov_down)) / geometry.fov) * geometry.height
    return column, row


def _near(coordinate: npt.NDArray[np.float64], size: int) -> npt.NDArray[np.bool_]:
    """Within the tolerance of an edge between two pixels (the image's borders clamp)."""
    nearest = np.rint(coordinate)
    inside = (nearest >= 1) & (nearest <= size - 1)
    near: npt.NDArray[np.bool_] = inside & (np.abs(coordinate - nearest) < EDGE_TOLERANCE * size)
    return near


def edge_points(
    points: npt.NDArray[np.float32], geometry: SensorGeometry
) -> tuple[int, npt.NDArray[np.bool_]]:
    """How many points lie within EDGE_TOLERANCE of a pixel edge, and the pixels [H, W] on both
    sides of their edges (where rounding may put them)."""
    column, row = exact_coordinates(points, geometry)
    edge = _near(column, geometry.width) | _near(row, geometry.height)
    pixels = np.zeros(geometry.shape, dtype=bool)
    for row_shift in (-1, 1):
        for column_shift in (-1, 1):
            rows = np.floor(row[edge] + row_shift * EDGE_TOLERANCE * geometry.height)
            columns = np.floor(column[edge] + column_shift * EDGE_TOLERANCE * geometry.width)
            pixels[
                np.clip(rows, 0, geometry.height - 1).astype(int),
                np.clip(columns, 0, geometry.width - 1).astype(int),
            ] = True
    return int(edge.sum()), pixels
