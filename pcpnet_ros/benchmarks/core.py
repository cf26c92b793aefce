"""Timings of the numerical core: projection, PointCloud2 decoding/encoding and Chamfer distance.

Each figure is the median of repeated runs in this process, next to a reference-style baseline
(the reference implementation's argsort projection, a per-field copy decode) and their ratio.
"""

from __future__ import annotations

import math
import os
import platform
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

from pcpnet_ros.metrics import chamfer_distance, chamfer_timings
from pcpnet_ros.range_image import KITTI_HDL64, SensorGeometry, project
from pcpnet_ros.sources import open_source

__all__ = ["Timing", "core_timings", "cpu_description", "read_points", "reference_projection"]


def cpu_description() -> str:
    """The CPU's model name and the cores this process may use: timings are only comparable on
    the same machine."""
    name = platform.processor() or platform.machine()
    cpuinfo = Path("/proc/cpuinfo")  # Linux: the model name, which platform does not give
    if cpuinfo.is_file():
        models = [
            line for line in cpuinfo.read_text().splitlines() if line.startswith("model name")
        ]
        name = models[0].split(":", 1)[1].strip() if models else name
    return f"CPU {name}, {len(os.sched_getaffinity(0))} cores"


def read_points(spec: str | Path | None, count: int) -> tuple[str, list[npt.NDArray[np.float32]]]:
    """The first `count` scans' points [N, >=3] of the source `spec` (see open_source; None: a
    simulated drive, seed 0) and the source's description."""
    with open_source(f"sim:scans={count}" if spec is None else spec) as source:
        return str(source), [source.scan(i).points for i in range(min(count, len(source)))]


@dataclass(frozen=True)
class Timing:
    """Median and spread (min..max) of one measured step, in milliseconds."""

    name: str
    median_ms: float
    low_ms: float
    high_ms: float

    def line(self, baseline: Timing | None = None) -> str:
        """One printable row, with the ratio to `baseline` when given."""
        text = (
            f"{self.name:<44} {self.median_ms:9.2f} ms  [{self.low_ms:.2f} .. {self.high_ms:.2f}]"
        )
        if baseline is not None:
            text += f"  {baseline.median_ms / self.median_ms:5.2f}x faster than baseline"
        return text


def measure(name: str, step: Callable[[], object], repeats: int, warmup: int = 2) -> Timing:
    """Time `step` `repeats` times after `warmup` calls."""
    for _ in range(warmup):
        step()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        samples.append((time.perf_counter() - start) * 1e3)
    return Timing(name, statistics.median(samples), min(samples), max(samples))


def reference_projection(
    points: npt.NDArray[np.float32], geometry: SensorGeometry = KITTI_HDL64
) -> npt.NDArray[np.float32]:
    """The reference implementation's projection (full argsort by depth), the speed baseline."""
    depth = np.linalg.norm(points[:, :3], 2, axis=1)
    yaw = -np.arctan2(points[:, 1], points[:, 0])
    pitch = np.arcsin(points[:, 2] / depth)
    column = 0.5 * (yaw / math.pi + 1.0) * geometry.width
    row = (1.0 - (pitch + abs(geometry.fov_down)) / geometry.fov) * geometry.height
    column = np.maximum(0, np.minimum(geometry.width - 1, np.floor(column))).astype(np.int32)
    row = np.maximum(0, np.minimum(geometry.height - 1, np.floor(row))).astype(np.int32)
    order = np.argsort(depth)[::-1]
    image = np.full(geometry.shape, -1, dtype=np.float32)
    image[row[order], column[order]] = depth[order]
    return image


def core_timings(points: npt.NDArray[np.float32], repeats: int = 30) -> list[str]:
    """Printable rows for projection, decoding and Chamfer on one scan [N, >=3]."""
    from sensor_msgs.msg import PointCloud2, PointField  # message types only, no rclpy node
    from std_msgs.msg import Header

    from pcpnet_ros.pointcloud2 import encode, read_xyz

    rows = [f"scan: {len(points)} points"]
    baseline = measure(
        "projection, reference argsort (baseline)", lambda: reference_projection(points), repeats
    )
    ours = measure("projection, pcpnet_ros.range_image.project", lambda: project(points), repeats)
    rows += [baseline.line(), ours.line(baseline)]

    message = encode(
        points[:, :3],
        Header(frame_id="velodyne"),
        PointCloud2,
        PointField,
        {"intensity": points[:, 3]} if points.shape[1] > 3 else None,
    )

    def copy_decode() -> npt.NDArray[np.float32]:
        raw = np.frombuffer(bytes(message.data), dtype=np.uint8)
        records = raw.reshape(-1, message.point_step)
        return np.stack([records[:, o : o + 4].copy().view(np.float32)[:, 0] for o in (0, 4, 8)], 1)

    copied = measure("decode PointCloud2 x,y,z, per-field copies (baseline)", copy_decode, repeats)
    viewed = measure(
        "decode PointCloud2 x,y,z, read_xyz (view)", lambda: read_xyz(message), repeats
    )
    encoded = measure(
        "encode PointCloud2 x,y,z + intensity (rclpy)",
        lambda: encode(
            points[:, :3], Header(), PointCloud2, PointField, {"intensity": points[:, 3]}
        ),
        repeats,
    )
    rows += [copied.line(), viewed.line(copied), encoded.line()]

    projected = project(points).points()
    shifted = projected + np.float32(0.5)
    chamfer = measure(
        f"chamfer_distance exact, {len(projected)} vs {len(shifted)} points",
        lambda: chamfer_distance(projected, shifted),
        max(3, repeats // 10),
    )
    rows.append(chamfer.line())
    rows += chamfer_timings(shifted, projected)  # hollow shells: the KD-tree's worst case
    return rows
