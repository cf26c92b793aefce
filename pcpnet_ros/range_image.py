"""Spherical projection of LiDAR scans to range images and back, as PCPNet does it.

Conventions (see PCPNet's reference implementation): yaw = -atan2(y, x), pitch = asin(z / r),
column = floor(0.5 * (yaw / pi + 1) * W), row = floor((1 - (pitch + |fov_down|) / fov) * H), both
clamped to the image; the nearest point wins a pixel; empty pixels hold -1. Points are not filtered
by range (min/max range only scale the network output), but r = 0 and non-finite points are dropped.

A point gets the same pixel on every CPU: the floor of its column and row coordinates computed in
float64 (pcpnet_ros.angles: an arc tangent from basic operations only, whose bits do not depend on
the CPU's SIMD code). Most points take a float32 shortcut in the reference's order (torch's
atan2, numpy's asin, which differ in the last bit between CPUs): a coordinate further than
EDGE_MARGIN of the image size from a pixel edge floors to the same pixel whatever those bits; the
few nearer ones are recomputed in float64. Pixels therefore equal the reference's (float32 on
whatever CPU it ran) except where a point lies within float32 rounding of a pixel edge.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import numpy.typing as npt

from pcpnet_ros.angles import atan2
from pcpnet_ros.errors import PcpnetError

__all__ = [
    "EDGE_MARGIN",
    "EMPTY",
    "KITTI_HDL64",
    "NUSCENES_HDL32",
    "OUSTER_OS1_32",
    "OUSTER_OS1_64",
    "OUSTER_OS1_128",
    "OUSTER_OS1_128_2048",
    "OUSTER_OS2_128",
    "PRESETS",
    "VELODYNE_HDL32",
    "Projection",
    "RangeImageError",
    "SensorGeometry",
    "project",
    "reproject",
    "reprojection_factors",
    "scan_channels",
]

EMPTY = -1.0
"""Value of a range-image pixel that no point hit."""

EDGE_MARGIN = 2.0**-18
"""Fraction of the image's width (height) within which a float32 column (row) coordinate counts
as near a pixel edge and is recomputed in float64: float32 coordinates are within 2^-22 of the
size of the exact ones (atan2 / asin within a few ulps on any CPU), 16x less."""


class RangeImageError(PcpnetError, ValueError):
    """Input that cannot be projected or re-projected (wrong shape or geometry)."""


@dataclass(frozen=True)
class SensorGeometry:
    """Range-image geometry of a spinning LiDAR: image size, vertical field of view, ranges."""

    height: int
    width: int
    fov_up_deg: float
    fov_down_deg: float
    min_range: float
    max_range: float

    def __post_init__(self) -> None:
        if self.height <= 0 or self.width <= 0:
            raise RangeImageError(f"image size must be positive, got {self.height} x {self.width}")
        if self.fov_up_deg <= self.fov_down_deg:
            raise RangeImageError(
                f"fov_up_deg ({self.fov_up_deg}) must be above fov_down_deg ({self.fov_down_deg})"
            )
        if not 0 <= self.min_range < self.max_range:
            raise RangeImageError(
                f"need 0 <= min_range < max_range, got {self.min_range} and {self.max_range}"
            )

    @property
    def shape(self) -> tuple[int, int]:
        """(height, width) of the range image."""
        return (self.height, self.width)

    @property
    def fov_up(self) -> float:
        """Upper field-of-view limit in radians."""
        return self.fov_up_deg / 180.0 * math.pi

    @property
    def fov_down(self) -> float:
        """Lower field-of-view limit in radians."""
        return self.fov_down_deg / 180.0 * math.pi

    @property
    def fov(self) -> float:
        """Vertical field of view in radians, |fov_up| + |fov_down| as in the reference."""
        return abs(self.fov_up) + abs(self.fov_down)

    def to_dict(self) -> dict[str, float | int]:
        """Plain-JSON form, used in model-file metadata."""
        return {
            "height": self.height,
            "width": self.width,
            "fov_up_deg": self.fov_up_deg,
            "fov_down_deg": self.fov_down_deg,
            "min_range": self.min_range,
            "max_range": self.max_range,
        }

    @classmethod
    def from_dict(cls, values: dict[str, float | int]) -> SensorGeometry:
        """Inverse of to_dict; raises RangeImageError naming a missing key."""
        try:
            return cls(
                height=int(values["height"]),
                width=int(values["width"]),
                fov_up_deg=float(values["fov_up_deg"]),
                fov_down_deg=float(values["fov_down_deg"]),
                min_range=float(values["min_range"]),
                max_range=float(values["max_range"]),
            )
        except KeyError as error:
            raise RangeImageError(f"sensor geometry lacks {error.args[0]!r}") from None


KITTI_HDL64 = SensorGeometry(64, 2048, 3.0, -25.0, 1.0, 85.0)
"""Velodyne HDL-64E as in KITTI and PCPNet."""

NUSCENES_HDL32 = SensorGeometry(32, 1024, 10.0, -30.0, 1.0, 85.0)
"""Velodyne HDL-32E as in nuScenes."""

VELODYNE_HDL32 = SensorGeometry(32, 1024, 11.34, -31.34, 1.0, 85.0)
"""Velodyne HDL-32E: beams +10.67 to -30.67 deg in 1.33 deg steps (about 2170 firings per turn
at 10 Hz); the image reaches half a beam spacing beyond the outermost beams, so that each beam
falls in the middle of its own row (an image edge on a beam would split it between two rows)."""

OUSTER_OS1_32 = SensorGeometry(32, 1024, 22.5, -22.5, 1.0, 85.0)
"""Ouster OS1-32, uniform beams over 45 deg (+-22.5) in 1.41 deg steps, lidar_mode 1024x10: one
row per beam, the beams in the middle of the rows as for VELODYNE_HDL32. Ranges (here and in the
other presets) are PCPNet's output scaling, 1-85 m as the authors', not the sensors' limits."""

OUSTER_OS1_64 = SensorGeometry(64, 1024, 22.5, -22.5, 1.0, 85.0)
"""Ouster OS1-64 (uniform beams, +-22.5 deg), lidar_mode 1024x10."""

OUSTER_OS1_128 = SensorGeometry(128, 1024, 22.5, -22.5, 1.0, 85.0)
"""Ouster OS1-128 (+-22.5 deg, 0.35 deg rows), lidar_mode 1024x10."""

OUSTER_OS1_128_2048 = SensorGeometry(128, 2048, 22.5, -22.5, 1.0, 85.0)
"""Ouster OS1-128, lidar_mode 2048x10."""

OUSTER_OS2_128 = SensorGeometry(128, 2048, 11.25, -11.25, 1.0, 85.0)
"""Ouster OS2-128 (long range, +-11.25 deg, 0.18 deg rows), lidar_mode 2048x10."""

PRESETS: dict[str, SensorGeometry] = {
    "kitti_hdl64": KITTI_HDL64,
    "nuscenes_hdl32": NUSCENES_HDL32,
    "hdl32": VELODYNE_HDL32,
    "os1_32": OUSTER_OS1_32,
    "os1_64": OUSTER_OS1_64,
    "os1_128": OUSTER_OS1_128,
    "os1_128_2048": OUSTER_OS1_128_2048,
    "os2_128": OUSTER_OS2_128,
}
"""Geometry presets by name; the names other than nuscenes_hdl32 are also `simulate --sensor`
presets (pcpnet_ros.sim.sensor.SENSORS)."""


@dataclass(frozen=True)
class Projection:
    """One scan as a range image: range [H, W] (-1 empty), xyz [H, W, 3] and index [H, W] (-1 empty)
    of the point that won each pixel."""

    range: npt.NDArray[np.float32]
    xyz: npt.NDArray[np.float32]
    index: npt.NDArray[np.int32]

    @property
    def valid(self) -> npt.NDArray[np.bool_]:
        """Pixels that hold a point."""
        return self.index >= 0

    def points(self) -> npt.NDArray[np.float32]:
        """Original x, y, z of the winning points, one per valid pixel (row-major): the ground truth
        that PCPNet's metrics compare against."""
        return self.xyz[self.valid]


def _check_points(points: npt.ArrayLike) -> npt.NDArray[np.float32]:
    array = np.asarray(points)
    if array.ndim != 2 or array.shape[1] < 3:
        raise RangeImageError(f"points must be an (N, >=3) array, got shape {array.shape}")
    return array[:, :3].astype(np.float32, copy=False)


class _Scratch:
    """Reusable temporaries of `project` for one thread: fresh multi-megabyte arrays per scan cost
    more in page faults than the arithmetic itself."""

    def __init__(self, capacity: int, pixels: int) -> None:
        self.capacity = capacity
        self.coordinates = np.empty((4, capacity + 1), dtype=np.float32)
        self.rows = np.empty((capacity + 1, 3), dtype=np.float32)
        self.angles = np.empty((3, capacity), dtype=np.float32)
        self.pixel = np.empty(capacity, dtype=np.int32)
        self.column = np.empty(capacity, dtype=np.int32)
        self.nearest = np.empty(pixels, dtype=np.float32)
        self.winner = np.empty(pixels, dtype=np.int32)


_scratch = threading.local()


SCRATCH_POINTS = 131072
"""Points the scratch buffers hold at least (a 64-beam scan fits)."""


def _scratch_for(count: int, pixels: int) -> _Scratch:
    """This thread's scratch for `count` points: grown when too small, and shrunk back when more
    than 4x too large, so one outlier cloud does not keep its memory for the process's life."""
    scratch: _Scratch | None = getattr(_scratch, "value", None)
    needed = max(count, SCRATCH_POINTS)
    if (
        scratch is None
        or not needed <= scratch.capacity <= 4 * needed
        or len(scratch.nearest) != pixels
    ):
        _scratch.value = scratch = None  # free the old buffers before allocating new ones
        scratch = _Scratch(needed, pixels)
        _scratch.value = scratch
    return scratch


def _atan2_float32(
    y: npt.NDArray[np.float32], x: npt.NDArray[np.float32], out: npt.NDArray[np.float32]
) -> None:
    """atan2(y, x) into `out` with torch's vectorised float32 arc tangent (numpy's is scalar
    code on a CPU without AVX-512); torch is imported here, so that the tools that only
    publish clouds (the player, the client) never load it."""
    import torch

    torch.atan2(torch.from_numpy(y), torch.from_numpy(x), out=torch.from_numpy(out))


def _near_edge(
    coordinate: npt.NDArray[np.float32], size: int, distance: npt.NDArray[np.float32]
) -> npt.NDArray[np.bool_]:
    """Which float32 coordinates lie within EDGE_MARGIN * size of an integer (`distance` is
    scratch of the same length)."""
    np.rint(coordinate, out=distance)
    distance -= coordinate
    np.abs(distance, out=distance)
    near: npt.NDArray[np.bool_] = distance < np.float32(EDGE_MARGIN * size)
    return near


def _exact_column(
    x: npt.NDArray[np.float32], y: npt.NDArray[np.float32], geometry: SensorGeometry
) -> npt.NDArray[np.float64]:
    """Column coordinates in float64, the same bits on every CPU (yaw from `atan2`)."""
    yaw = -atan2(y, x)
    column: npt.NDArray[np.float64] = 0.5 * (yaw / math.pi + 1.0) * geometry.width
    return column


def _exact_row(
    x: npt.NDArray[np.float32],
    y: npt.NDArray[np.float32],
    z: npt.NDArray[np.float32],
    geometry: SensorGeometry,
) -> npt.NDArray[np.float64]:
    """Row coordinates in float64, the same bits on every CPU: pitch = asin(z / r) as
    atan2(z, sqrt(x^2 + y^2))."""
    x64, y64 = x.astype(np.float64), y.astype(np.float64)
    pitch = atan2(z, np.sqrt(x64 * x64 + y64 * y64))
    row: npt.NDArray[np.float64] = (
        1.0 - (pitch + abs(geometry.fov_down)) / geometry.fov
    ) * geometry.height
    return row


def project(points: npt.ArrayLike, geometry: SensorGeometry = KITTI_HDL64) -> Projection:
    """Project one scan ((N, >=3) array, x, y, z first) to a range image; the nearest point wins.

    Instead of the reference's full argsort by depth, each pixel's minimum depth is found with one
    unbuffered scatter-min, and the winners are the points whose depth equals their pixel's minimum.
    Depth is float32 in the reference's order ((x^2 + y^2) + z^2 as np.linalg.norm sums it); pixels
    are those of the float64 coordinates (see the module's docstring).
    """
    xyz = _check_points(points)
    height, width = geometry.shape
    scratch = _scratch_for(len(xyz), height * width)
    coordinates = scratch.coordinates[:, : len(xyz)]
    np.copyto(coordinates[:3], xyz.T)
    x, y, z, depth = coordinates
    np.multiply(x, x, out=depth)
    depth += y * y
    depth += z * z
    np.sqrt(depth, out=depth)
    if not (depth > 0).all() or not np.isfinite(depth).all():
        (kept_index,) = np.nonzero(np.isfinite(depth) & (depth > 0))
        xyz = xyz[kept_index]
        coordinates[:, : len(kept_index)] = coordinates[:, kept_index]
        coordinates = coordinates[:, : len(kept_index)]
        x, y, z, depth = coordinates
    else:
        kept_index = None
    count = len(depth)
    column, row, distance = scratch.angles[:, :count]

    _atan2_float32(y, x, column)
    column *= np.float32(-1.0)
    column /= np.float32(math.pi)
    column += np.float32(1.0)
    column *= np.float32(0.5)
    column *= np.float32(width)
    np.divide(z, depth, out=row)
    np.arcsin(row, out=row)
    row += np.float32(abs(geometry.fov_down))
    row /= np.float32(geometry.fov)
    np.subtract(np.float32(1.0), row, out=row)
    row *= np.float32(height)
    # clamp(floor(v), 0, size - 1): truncation equals floor once negatives are clamped to 0
    pixel, column_index = scratch.pixel[:count], scratch.column[:count]
    np.clip(row, 0, height - 1, out=pixel, casting="unsafe")
    np.clip(column, 0, width - 1, out=column_index, casting="unsafe")
    (edge,) = np.nonzero(_near_edge(column, width, distance))
    if len(edge):
        exact = _exact_column(x[edge], y[edge], geometry)
        column_index[edge] = np.clip(np.floor(exact), 0, width - 1)
    (edge,) = np.nonzero(_near_edge(row, height, distance))
    if len(edge):
        exact = _exact_row(x[edge], y[edge], z[edge], geometry)
        pixel[edge] = np.clip(np.floor(exact), 0, height - 1)
    pixel *= width
    pixel += column_index

    nearest, winner = scratch.nearest, scratch.winner
    nearest.fill(np.inf)
    np.minimum.at(nearest, pixel, depth)
    (winners,) = np.nonzero(depth == nearest[pixel])
    # Winner of each pixel; `count` indexes a sentinel entry holding EMPTY where no point landed.
    winner.fill(count)
    winner[pixel[winners]] = winners

    ranges = scratch.coordinates[3, : count + 1]
    ranges[count] = EMPTY
    rows = scratch.rows[: count + 1]
    rows[:count], rows[count] = xyz, EMPTY
    range_image = np.take(ranges, winner).reshape(height, width)
    xyz_image = np.take(rows, winner, axis=0).reshape(height, width, 3)
    if kept_index is None:
        index = winner.copy()
    else:
        index = np.append(kept_index.astype(np.int32), np.int32(-1))[winner]
    index[winner == count] = -1
    return Projection(range=range_image, xyz=xyz_image, index=index.reshape(height, width))


@lru_cache(maxsize=8)
def _factors(geometry: SensorGeometry) -> npt.NDArray[np.float32]:
    height, width = geometry.shape
    yaw = math.pi * (1.0 - 2.0 * np.arange(width, dtype=np.float32) / width)
    elevation = (1.0 - np.arange(height, dtype=np.float32) / height) * geometry.fov
    pitch = elevation - abs(geometry.fov_down)
    cos_pitch = np.cos(pitch)[:, None]
    factors = np.stack(
        [
            cos_pitch * np.cos(yaw)[None, :],
            cos_pitch * np.sin(yaw)[None, :],
            np.broadcast_to(np.sin(pitch)[:, None], (height, width)),
        ],
        axis=-1,
    ).astype(np.float32)
    factors.setflags(write=False)
    return factors


def reprojection_factors(geometry: SensorGeometry = KITTI_HDL64) -> npt.NDArray[np.float32]:
    """Unit direction [H, W, 3] of each pixel's corner (read-only, cached): xyz = range * factor."""
    return _factors(geometry)


def reproject(
    range_image: npt.ArrayLike, geometry: SensorGeometry = KITTI_HDL64
) -> npt.NDArray[np.float32]:
    """Points (M, 3) of the pixels of a range image [H, W] with range > 0, row-major order."""
    ranges = np.asarray(range_image, dtype=np.float32)
    if ranges.shape != geometry.shape:
        raise RangeImageError(f"range image must be {geometry.shape}, got {ranges.shape}")
    flat = ranges.reshape(-1)
    (pixels,) = np.nonzero(flat > 0)
    points = np.take(_factors(geometry).reshape(-1, 3), pixels, axis=0)
    points *= np.take(flat, pixels)[:, None]
    return points


def scan_channels(
    projection: Projection, remission: npt.NDArray[np.float32] | None
) -> npt.NDArray[np.float32]:
    """A true scan as a five-channel RangeNet++ sees it [5, H, W], as lidar-bonnetal projects it:
    range, the winning point's own x, y, z and its remission (0 without one), -1 where empty."""
    channels = np.empty((5, *projection.range.shape), dtype=np.float32)
    channels[0] = projection.range
    channels[1:4] = projection.xyz.transpose(2, 0, 1)
    channels[4] = 0.0 if remission is None else remission
    channels[4][~projection.valid] = EMPTY
    return channels
