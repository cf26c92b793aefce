"""KITTI Odometry / SemanticKITTI sequences written as rosbag2 bags, one message set per scan.

    /kitti/velo/pointcloud   sensor_msgs/PointCloud2 in velo_link: x, y, z, intensity float32,
                             plus label uint32 when the sequence has labels
    /kitti/velo/odometry     nav_msgs/Odometry, frame odom, child velo_link (when poses exist)
    /tf                      tf2_msgs/TFMessage, the same odom -> velo_link transform

`odom` is the LiDAR frame of the sequence's first scan (scan 0, also with a frame range), so the
poses are KittiSequence.poses. Every message is stamped and logged at base epoch + times.txt
(10 Hz from 0 without times.txt), in integer nanoseconds. The offered QoS profiles are recorded
as `ros2 bag record` does: reliable, volatile, keep last 10 (/tf: keep last 100, as tf2_ros).
The bag is written to a temporary sibling and renamed into place, so a failure leaves nothing.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.errors import WriterError

from pcpnet_ros import pointcloud2
from pcpnet_ros.bags import messages
from pcpnet_ros.bags.errors import BagError
from pcpnet_ros.sources.kitti import KittiSequence

__all__ = [
    "CLOUD_TOPIC",
    "LIDAR_FRAME",
    "ODOMETRY_TOPIC",
    "ODOM_FRAME",
    "STORAGES",
    "TF_TOPIC",
    "BagSummary",
    "kitti_to_bag",
    "qos",
]

CLOUD_TOPIC = "/kitti/velo/pointcloud"
ODOMETRY_TOPIC = "/kitti/velo/odometry"
TF_TOPIC = "/tf"
LIDAR_FRAME = "velo_link"
ODOM_FRAME = "odom"
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
"""Storage plugin by name."""

_INFINITE = QosTime(sec=9223372036, nsec=854775807)
"""RMW_DURATION_INFINITE as `ros2 bag record` writes it."""


def qos(depth: int) -> Qos:
    """Reliable, volatile, keep-last `depth`, no deadline, lifespan or liveliness limit."""
    return Qos(
        history=QosHistory.KEEP_LAST,
        depth=depth,
        reliability=QosReliability.RELIABLE,
        durability=QosDurability.VOLATILE,
        deadline=_INFINITE,
        lifespan=_INFINITE,
        liveliness=QosLiveliness.AUTOMATIC,
        liveliness_lease_duration=_INFINITE,
        avoid_ros_namespace_conventions=False,
    )


@dataclass(frozen=True)
class BagSummary:
    """What `kitti_to_bag` wrote: the bag folder, its scans, points and size in bytes."""

    path: Path
    scans: int
    points: int
    size: int


def _write(
    sequence: KittiSequence,
    indices: range,
    bag: Path,
    storage: StoragePlugin,
    base_epoch_ns: int,
    progress: Callable[[int], None] | None,
) -> int:
    """Write the scans `indices` of `sequence` as the bag `bag`; returns the points written."""
    cloud_type = messages.TYPESTORE.types[messages.CLOUD]
    field_type = messages.TYPESTORE.types["sensor_msgs/msg/PointField"]
    points = 0
    with Writer(bag, version=9, storage_plugin=storage) as writer:
        cloud = writer.add_connection(
            CLOUD_TOPIC,
            messages.CLOUD,
            typestore=messages.TYPESTORE,
            offered_qos_profiles=[qos(10)],
        )
        posed = []
        if sequence.poses is not None:
            for topic, msgtype, depth, build in (
                (TF_TOPIC, messages.TF, 100, messages.transforms),
                (ODOMETRY_TOPIC, messages.ODOMETRY, 10, messages.odometry),
            ):
                connection = writer.add_connection(
                    topic, msgtype, typestore=messages.TYPESTORE, offered_qos_profiles=[qos(depth)]
                )
                posed.append((connection, build))
        for index in indices:
            scan = sequence.scan(index)
            stamp = base_epoch_ns + scan.stamp_ns
            for connection, build in posed:
                assert scan.pose is not None  # a sequence with poses has one for every scan
                data = messages.TYPESTORE.serialize_cdr(
                    build(stamp, ODOM_FRAME, LIDAR_FRAME, scan.pose), connection.msgtype
                )
                writer.write(connection, stamp, data)
            header = messages.header(stamp, LIDAR_FRAME)
            fields: dict[str, npt.NDArray[Any]] = {"intensity": scan.points[:, 3]}
            if scan.labels is not None:
                fields["label"] = scan.labels
            message = pointcloud2.encode(scan.xyz, header, cloud_type, field_type, fields)
            writer.write(cloud, stamp, messages.TYPESTORE.serialize_cdr(message, messages.CLOUD))
            points += len(scan.points)
            if progress is not None:
                progress(len(indices))
    return points


def kitti_to_bag(
    sequence_dir: Path,
    output: Path,
    *,
    storage: str = "mcap",
    frames: slice | None = None,
    base_epoch_ns: int = 0,
    force: bool = False,
    progress: Callable[[int], None] | None = None,
) -> BagSummary:
    """Write the KITTI sequence folder `sequence_dir` (holding velodyne/) as the rosbag2 bag
    folder `output`: scans `frames` (a slice of scan indices, default all), `storage` "mcap" or
    "sqlite3"; replaces an existing `output` only with `force`. Calls `progress` after each scan
    with the number of scans to write.

    Raises BagError (or KittiError for the sequence's files) naming the file at fault; on any
    failure nothing is left at `output` or beside it.
    """
    plugin = STORAGES.get(storage)
    if plugin is None:
        raise BagError(f"{output}: unknown storage {storage!r} (choose from {sorted(STORAGES)})")
    if (output.exists() or output.is_symlink()) and not force:
        raise BagError(f"{output}: already exists (use --force / force=True to replace it)")
    sequence = KittiSequence(sequence_dir, frame_id=LIDAR_FRAME)
    indices = range(len(sequence))[frames or slice(None)]
    if not indices:
        raise BagError(
            f"{sequence.path}: the frame range selects none of its {len(sequence)} scans "
            f"(0 to {len(sequence) - 1})"
        )
    selected = sequence.stamps_ns[np.asarray(indices)]
    first, last = base_epoch_ns + int(selected.min()), base_epoch_ns + int(selected.max())
    if first < 0 or last // 10**9 >= 2**31:
        raise BagError(
            f"{sequence.path / 'times.txt'}: stamps {first}..{last} ns (base epoch "
            f"{base_epoch_ns} ns) do not fit builtin_interfaces/Time (0 to 2**31 s)"
        )
    try:
        staging = Path(tempfile.mkdtemp(prefix=f".{output.name}.", dir=output.parent))
    except OSError as error:
        raise BagError(f"{output.parent}: cannot write ({error.strerror or error})") from None
    try:
        bag = staging / output.name
        try:
            points = _write(sequence, indices, bag, plugin, base_epoch_ns, progress)
        except (WriterError, OSError) as error:
            raise BagError(f"{output}: cannot write the bag ({error})") from None
        if output.exists() or output.is_symlink():
            old = staging / "replaced"
            output.rename(old)
        bag.rename(output)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    size = sum(path.stat().st_size for path in output.iterdir())
    return BagSummary(output, len(indices), points, size)
