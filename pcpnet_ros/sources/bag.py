"""Scans of a rosbag2 bag (MCAP or sqlite3, a bag folder or one storage file), read with rosbags.

The clouds are one sensor_msgs/PointCloud2 topic (the bag's only one, or the one named). Opening
the bag reads every cloud message once for its log time and header (stamp, frame_id), without
deserialising the points; a scan is decoded when accessed. Points are x, y, z plus intensity when
the cloud has that field (float32 [N, 4], else [N, 3]); labels come from a `label` field. Poses
come from a nav_msgs/Odometry topic (the only one, or the one named): the odometry message whose
child_frame_id is the scan's frame and whose stamp is nearest the scan's, within a tolerance,
re-expressed in the frame of the first scan that has a pose (normally the first scan).
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.interfaces import Connection
from rosbags.rosbag2 import ReaderError
from rosbags.serde import SerdeError

from pcpnet_ros import pointcloud2
from pcpnet_ros.bags import messages
from pcpnet_ros.bags.errors import BagError
from pcpnet_ros.scan import Scan
from pcpnet_ros.sources.base import ScanSource, SourceError

__all__ = ["POSE_TOLERANCE_NS", "BagSource", "BagSourceError"]


class BagSourceError(SourceError, BagError):
    """A bag that cannot be read as scans: a source's fault and a bag's, caught as either."""


POSE_TOLERANCE_NS = 1_000_000
"""Largest stamp difference (ns) between a scan and the odometry message that gives its pose."""

_READ_ERRORS = (AnyReaderError, ReaderError, SerdeError, OSError, ValueError, KeyError)


def _topic(path: Path, connections: list[Connection], msgtype: str, name: str | None) -> str | None:
    """The topic of `msgtype` named `name`, else the only one (None when there is none and no
    name was asked for); BagSourceError listing the candidates otherwise."""
    candidates = sorted({c.topic for c in connections if c.msgtype == msgtype})
    if name is not None:
        if name not in candidates:
            raise BagSourceError(f"{path}: no {msgtype} topic {name!r} (topics: {candidates})")
        return name
    if len(candidates) > 1:
        raise BagSourceError(f"{path}: several {msgtype} topics {candidates}; name one")
    return candidates[0] if candidates else None


class BagSource(ScanSource):
    """The scans of one PointCloud2 topic of the bag at `path`, with poses from odometry."""

    def __init__(
        self,
        path: Path | str,
        topic: str | None = None,
        odometry_topic: str | None = None,
        pose_tolerance_ns: int = POSE_TOLERANCE_NS,
    ) -> None:
        self.path = Path(path)
        try:
            self._reader = AnyReader([self.path], default_typestore=messages.TYPESTORE)
            self._reader.open()
        except _READ_ERRORS as error:
            raise BagSourceError(f"{self.path}: cannot open as a rosbag2 bag ({error})") from None
        try:
            self._index(topic, odometry_topic, pose_tolerance_ns)
        except BaseException:
            self._reader.close()
            raise

    def _index(self, topic: str | None, odometry_topic: str | None, tolerance: int) -> None:
        connections = self._reader.connections
        cloud_topic = _topic(self.path, connections, messages.CLOUD, topic)
        if cloud_topic is None:
            raise BagSourceError(f"{self.path}: no {messages.CLOUD} topic")
        self.topic = cloud_topic
        """The cloud topic read."""
        self._clouds = [c for c in connections if c.topic == cloud_topic]
        log, stamps, frames = [], [], []
        try:
            for _, log_ns, raw in self._reader.messages(self._clouds):
                stamp, frame_id = messages.cdr_header(raw)
                log.append(log_ns)
                stamps.append(stamp)
                frames.append(frame_id)
        except _READ_ERRORS as error:
            raise BagSourceError(f"{self.path}: cannot read {cloud_topic} ({error})") from None
        if not log:
            raise BagSourceError(f"{self.path}: {cloud_topic} holds no messages")
        self._log_ns = np.array(log, dtype=np.int64)
        self.stamps_ns = np.array(stamps, dtype=np.int64)
        """Header stamps of the scans (int64 ns [N])."""
        self.frame_ids = frames
        """Header frame_id of each scan."""
        self.odometry_topic = _topic(self.path, connections, messages.ODOMETRY, odometry_topic)
        """The odometry topic the poses come from, or None."""
        self.poses = self._match_poses(tolerance)
        """Pose of each scan [4, 4] relative to the first posed scan, or None per scan."""

    def _odometry(self) -> dict[str, tuple[npt.NDArray[np.int64], npt.NDArray[np.float64]]]:
        """child_frame_id -> (stamps ns [M] sorted, poses [M, 4, 4]) of the odometry topic."""
        by_frame: dict[str, list[tuple[int, npt.NDArray[np.float64]]]] = {}
        odometry = [c for c in self._reader.connections if c.topic == self.odometry_topic]
        try:
            for connection, _, raw in self._reader.messages(odometry):
                message: Any = self._reader.deserialize(raw, connection.msgtype)
                by_frame.setdefault(message.child_frame_id, []).append(
                    (messages.stamp_ns(message.header), messages.matrix(message.pose.pose))
                )
        except _READ_ERRORS as error:
            raise BagSourceError(
                f"{self.path}: cannot read {self.odometry_topic} ({error})"
            ) from None
        result = {}
        for frame, entries in by_frame.items():
            entries.sort(key=lambda entry: entry[0])
            stamps = np.array([stamp for stamp, _ in entries], dtype=np.int64)
            result[frame] = (stamps, np.stack([pose for _, pose in entries]))
        return result

    def _match_poses(self, tolerance: int) -> list[npt.NDArray[np.float64] | None]:
        poses: list[npt.NDArray[np.float64] | None] = [None] * len(self.stamps_ns)
        if self.odometry_topic is None:
            return poses
        frames = np.array(self.frame_ids)
        for frame, (stamps, frame_poses) in self._odometry().items():
            (scans,) = np.nonzero(frames == frame)
            wanted = self.stamps_ns[scans]
            right = np.searchsorted(stamps, wanted).clip(max=len(stamps) - 1)
            left = (right - 1).clip(min=0)
            closer_left = np.abs(stamps[left] - wanted) <= np.abs(stamps[right] - wanted)
            nearest = np.where(closer_left, left, right)
            near = np.abs(stamps[nearest] - wanted) <= tolerance
            for scan, match in zip(scans[near], nearest[near], strict=True):
                poses[scan] = frame_poses[match]
        first = next(((i, pose) for i, pose in enumerate(poses) if pose is not None), None)
        if first is None:
            return poses
        origin = np.linalg.inv(first[1])
        relative = [None if pose is None else origin @ pose for pose in poses]
        relative[first[0]] = np.eye(4)
        return relative

    def __len__(self) -> int:
        return len(self._log_ns)

    def __str__(self) -> str:
        return f"{self.path} {self.topic}"

    def _read(self, index: int) -> Scan:
        log_ns = int(self._log_ns[index])
        ordinal = index - int(np.searchsorted(self._log_ns, log_ns))
        try:
            found = self._reader.messages(self._clouds, start=log_ns, stop=log_ns + 1)
            connection, _, raw = next(itertools.islice(found, ordinal, None))
            cloud: Any = self._reader.deserialize(raw, connection.msgtype)
        except (*_READ_ERRORS, StopIteration) as error:
            raise BagSourceError(
                f"{self.path}: cannot read scan {index} of {self.topic} ({error})"
            ) from None
        try:
            scan = pointcloud2.to_scan(cloud, pose=self.poses[index])
        except pointcloud2.PointCloudError as error:
            raise BagSourceError(f"{self.path}: scan {index} of {self.topic}: {error}") from None
        return scan

    def close(self) -> None:
        """Close the bag's files."""
        if self._reader.stack is not None:
            self._reader.close()
