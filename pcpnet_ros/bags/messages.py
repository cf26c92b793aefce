"""The ROS 2 Jazzy message types of rosbags, and conversions between them and numpy.

Stamps travel as integer nanoseconds (exact); poses as 4x4 float64 matrices, whose rotation is
stored as a unit quaternion (so a rotation that is not quite orthonormal comes back orthonormal).
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import numpy.typing as npt
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

__all__ = [
    "CLOUD",
    "ODOMETRY",
    "TF",
    "TYPESTORE",
    "cdr_header",
    "header",
    "matrix",
    "odometry",
    "stamp_ns",
    "transforms",
]

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
"""Message classes and (de)serialisation, pinned to ROS 2 Jazzy."""

CLOUD = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"

_NS = 1_000_000_000
_INT32_MAX = 2**31 - 1


def _type(name: str) -> Any:
    return TYPESTORE.types[name]


def header(stamp: int, frame_id: str) -> Any:
    """A std_msgs/Header at `stamp` ns since the epoch (0 <= sec < 2**31)."""
    if not 0 <= stamp // _NS <= _INT32_MAX:
        raise ValueError(f"stamp {stamp} ns does not fit builtin_interfaces/Time")
    time = _type("builtin_interfaces/msg/Time")(sec=stamp // _NS, nanosec=stamp % _NS)
    return _type("std_msgs/msg/Header")(stamp=time, frame_id=frame_id)


def stamp_ns(message_header: Any) -> int:
    """The stamp of a std_msgs/Header in integer nanoseconds."""
    return int(message_header.stamp.sec) * _NS + int(message_header.stamp.nanosec)


def cdr_header(raw: bytes | memoryview) -> tuple[int, str]:
    """Stamp (ns) and frame_id of a CDR-serialised message whose first field is a std_msgs/Header,
    read from its first bytes without deserialising the rest (e.g. a cloud's points)."""
    head = bytes(raw[:16])
    if len(head) < 16 or head[0] != 0 or head[1] not in {0, 1}:
        raise ValueError(f"not a plain CDR message starting with a header: {head[:4]!r}")
    sec, nanosec, length = struct.unpack_from("<iII" if head[1] else ">iII", head, 4)
    frame_id = bytes(raw[16 : 16 + length])
    if length < 1 or len(frame_id) != length or frame_id[-1]:
        raise ValueError(f"header frame_id of {length} bytes overruns the message")
    return sec * _NS + nanosec, frame_id[:-1].decode()


def _translation_rotation(pose: npt.NDArray[np.float64]) -> tuple[Any, Any]:
    x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
    translation = _type("geometry_msgs/msg/Vector3")(*map(float, pose[:3, 3]))
    rotation = _type("geometry_msgs/msg/Quaternion")(x=x, y=y, z=z, w=w)
    return translation, rotation


def odometry(stamp: int, frame_id: str, child_frame_id: str, pose: npt.NDArray[np.float64]) -> Any:
    """A nav_msgs/Odometry: `child_frame_id`'s pose [4, 4] in `frame_id`, zero twist and
    covariances (unknown)."""
    translation, rotation = _translation_rotation(pose)
    point = _type("geometry_msgs/msg/Point")(x=translation.x, y=translation.y, z=translation.z)
    covariance = np.zeros(36)
    zero = _type("geometry_msgs/msg/Vector3")(0.0, 0.0, 0.0)
    return _type(ODOMETRY)(
        header=header(stamp, frame_id),
        child_frame_id=child_frame_id,
        pose=_type("geometry_msgs/msg/PoseWithCovariance")(
            pose=_type("geometry_msgs/msg/Pose")(position=point, orientation=rotation),
            covariance=covariance,
        ),
        twist=_type("geometry_msgs/msg/TwistWithCovariance")(
            twist=_type("geometry_msgs/msg/Twist")(linear=zero, angular=zero),
            covariance=covariance,
        ),
    )


def transforms(
    stamp: int, frame_id: str, child_frame_id: str, pose: npt.NDArray[np.float64]
) -> Any:
    """A tf2_msgs/TFMessage with the one transform `frame_id` -> `child_frame_id` [4, 4]."""
    translation, rotation = _translation_rotation(pose)
    transform = _type("geometry_msgs/msg/TransformStamped")(
        header=header(stamp, frame_id),
        child_frame_id=child_frame_id,
        transform=_type("geometry_msgs/msg/Transform")(translation=translation, rotation=rotation),
    )
    return _type(TF)(transforms=[transform])


def matrix(pose: Any) -> npt.NDArray[np.float64]:
    """A geometry_msgs/Pose as a 4x4 float64 matrix."""
    result = np.eye(4)
    q = pose.orientation
    result[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    result[:3, 3] = (pose.position.x, pose.position.y, pose.position.z)
    return result
