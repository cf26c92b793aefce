"""The predictor's ego-motion: where each scan's pose [4, 4] comes from, and the odometry messages.

Three sources (parameter `ego_motion`): `kiss_icp` (one StreamOdometry over the stream, each
scan registered once on arrival), `odometry_topic` (nav_msgs/Odometry from elsewhere, matched to
each scan by stamp, the extrinsic from the message's child frame to the cloud's frame applied) or
`none`. `OdometryMatcher` keeps the recent odometry messages and the scans waiting for theirs,
both bounded; the node publishes the pose it used as nav_msgs/Odometry (`odometry_message`).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Generic, TypeVar

import numpy as np
import numpy.typing as npt
from builtin_interfaces.msg import Time
from nav_msgs.msg import Odometry
from std_msgs.msg import Header

__all__ = [
    "EGO_MOTION_SOURCES",
    "IDENTITY_EXTRINSIC",
    "ODOMETRY_HISTORY",
    "ODOMETRY_WAIT_SCANS",
    "UNKNOWN_COVARIANCE",
    "OdometryMatcher",
    "Released",
    "extrinsic_matrix",
    "odometry_message",
    "pose_matrix",
    "pose_of",
]

EGO_MOTION_SOURCES = ("kiss_icp", "odometry_topic", "none")
IDENTITY_EXTRINSIC = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]
"""x, y, z, qx, qy, qz, qw: the cloud's frame is the odometry's child frame."""

ODOMETRY_HISTORY = 256
"""Odometry messages kept for matching: over 2 s of a 100 Hz wheel odometry."""

ODOMETRY_WAIT_SCANS = 3
"""A scan still unmatched once this many newer scans wait behind it is skipped: its odometry
is not coming (or comes too late to predict from)."""

UNKNOWN_COVARIANCE = -1.0
"""Element 0 of a covariance nobody estimated (the REP-145 convention for unknown data)."""


def pose_matrix(position: Sequence[float], quaternion: Sequence[float]) -> npt.NDArray[np.float64]:
    """The rigid transform [4, 4] of a translation (x, y, z) and a quaternion (x, y, z, w),
    normalised here (ValueError for a zero quaternion)."""
    q = np.asarray(quaternion, dtype=np.float64)
    norm = float(np.linalg.norm(q))
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"quaternion {list(quaternion)} has no direction")
    x, y, z, w = q / norm
    matrix = np.eye(4)
    matrix[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    matrix[:3, 3] = position
    return matrix


def extrinsic_matrix(values: Sequence[float]) -> npt.NDArray[np.float64]:
    """The parameter odometry_extrinsic [x, y, z, qx, qy, qz, qw] as a transform [4, 4]: the
    cloud's frame in the odometry's child frame (ValueError naming what is wrong)."""
    if len(values) != 7:
        raise ValueError(f"needs 7 numbers [x, y, z, qx, qy, qz, qw], got {len(values)}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"needs finite numbers, got {list(values)}")
    return pose_matrix(values[:3], values[3:])


def _quaternion(rotation: npt.NDArray[np.float64]) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix [3, 3], w >= 0 (Shepperd: the largest of the four
    is computed from the diagonal, the others from it)."""
    m = rotation
    trace = float(np.trace(m))
    diagonal = [trace, m[0, 0], m[1, 1], m[2, 2]]
    largest = int(np.argmax(diagonal))
    if largest == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4)
    elif largest == 1:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = (s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s)
    elif largest == 2:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = ((m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s)
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = ((m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s)
    sign = -1.0 if q[3] < 0 else 1.0
    x, y, z, w = (sign * float(value) for value in q)
    return x, y, z, w


def odometry_message(
    stamp: Time, frame_id: str, child_frame_id: str, pose: npt.NDArray[np.float64]
) -> Odometry:
    """nav_msgs/Odometry of `pose` [4, 4] (child_frame_id in frame_id); pose and twist
    covariances unknown (element 0 is UNKNOWN_COVARIANCE), the twist left zero."""
    message = Odometry(header=Header(stamp=stamp, frame_id=frame_id), child_frame_id=child_frame_id)
    position = message.pose.pose.position
    position.x, position.y, position.z = (float(v) for v in pose[:3, 3])
    orientation = message.pose.pose.orientation
    orientation.x, orientation.y, orientation.z, orientation.w = _quaternion(pose[:3, :3])
    message.pose.covariance[0] = UNKNOWN_COVARIANCE
    message.twist.covariance[0] = UNKNOWN_COVARIANCE
    return message


def pose_of(message: Odometry) -> npt.NDArray[np.float64]:
    """The pose [4, 4] of an Odometry message: its child frame in its header's frame."""
    p, q = message.pose.pose.position, message.pose.pose.orientation
    return pose_matrix((p.x, p.y, p.z), (q.x, q.y, q.z, q.w))


T = TypeVar("T")


@dataclass(frozen=True)
class Released(Generic[T]):
    """A waiting scan whose fate is known: its pose (odometry pose times the extrinsic) and the
    odometry's frame, or None when its odometry is not coming."""

    scan: T
    stamp_ns: int
    pose: npt.NDArray[np.float64] | None
    frame_id: str = ""


class OdometryMatcher(Generic[T]):
    """Scans matched to odometry messages by stamp: a scan takes the message nearest its stamp
    within `tolerance_ns`, whichever arrives first. Scans leave in arrival order (a window takes
    them in order): matched, or given up once odometry newer than its stamp came without a match
    or ODOMETRY_WAIT_SCANS newer scans wait behind it. Memory is bounded: ODOMETRY_HISTORY
    messages, ODOMETRY_WAIT_SCANS + 1 scans."""

    def __init__(self, extrinsic: npt.NDArray[np.float64], tolerance_ns: int) -> None:
        self.extrinsic = extrinsic
        self.tolerance_ns = tolerance_ns
        self._odometry: deque[tuple[int, str, npt.NDArray[np.float64]]] = deque(
            maxlen=ODOMETRY_HISTORY
        )
        self._waiting: deque[tuple[int, T]] = deque()

    @property
    def waiting(self) -> int:
        """Scans waiting for their odometry."""
        return len(self._waiting)

    def add_odometry(self, message: Odometry) -> list[Released[T]]:
        """Keep one odometry message; the waiting scans this releases, in order."""
        stamp = message.header.stamp
        stamp_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        self._odometry.append((stamp_ns, message.header.frame_id, pose_of(message)))
        return self._release()

    def add_scan(self, stamp_ns: int, scan: T) -> list[Released[T]]:
        """Queue one scan; the waiting scans (this one included) this releases, in order."""
        self._waiting.append((stamp_ns, scan))
        return self._release()

    def _match(self, stamp_ns: int) -> tuple[str, npt.NDArray[np.float64]] | None:
        best = None
        for odometry_ns, frame_id, pose in self._odometry:
            offset = abs(odometry_ns - stamp_ns)
            if offset <= self.tolerance_ns and (best is None or offset < best[0]):
                best = (offset, frame_id, pose)
        return None if best is None else (best[1], best[2])

    def _release(self) -> list[Released[T]]:
        released: list[Released[T]] = []
        newest = max((odometry[0] for odometry in self._odometry), default=None)
        while self._waiting:
            stamp_ns, scan = self._waiting[0]
            match = self._match(stamp_ns)
            if match is not None:
                frame_id, pose = match
                released.append(Released(scan, stamp_ns, pose @ self.extrinsic, frame_id))
            elif (newest is not None and newest > stamp_ns + self.tolerance_ns) or len(
                self._waiting
            ) > ODOMETRY_WAIT_SCANS:
                released.append(Released(scan, stamp_ns, None))
            else:
                break
            self._waiting.popleft()
        return released
