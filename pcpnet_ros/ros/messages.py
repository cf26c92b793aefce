"""rclpy message helpers: stamps <-> seconds, images and clouds built without per-byte copies."""

from __future__ import annotations

import array
from collections.abc import Mapping
from typing import Any, cast

import numpy as np
import numpy.typing as npt
from builtin_interfaces.msg import Time
from sensor_msgs.msg import Image, PointCloud2, PointField
from std_msgs.msg import Header

from pcpnet_ros.pointcloud2 import encode

__all__ = ["cloud", "header", "header_ns", "image", "nanoseconds", "seconds", "stamp", "stamp_ns"]

_ENCODINGS = {np.dtype(np.float32): "32FC", np.dtype(np.uint8): "8UC"}


def nanoseconds(time: Time) -> int:
    """A builtin_interfaces/Time as integer nanoseconds (exact)."""
    return int(time.sec) * 1_000_000_000 + int(time.nanosec)


def seconds(time: Time) -> float:
    """A builtin_interfaces/Time as float seconds (for display and float-stamped data)."""
    return time.sec + time.nanosec * 1e-9


def stamp_ns(value: int) -> Time:
    """Integer nanoseconds as a builtin_interfaces/Time (exact)."""
    sec, nanosec = divmod(value, 1_000_000_000)
    return Time(sec=sec, nanosec=nanosec)


def stamp(value: float) -> Time:
    """Float seconds as a builtin_interfaces/Time (nanoseconds rounded)."""
    return stamp_ns(round(value * 1e9))


def header(frame_id: str, time: float) -> Header:
    """A Header in `frame_id` at `time` seconds."""
    return Header(frame_id=frame_id, stamp=stamp(time))


def header_ns(frame_id: str, time_ns: int) -> Header:
    """A Header in `frame_id` at `time_ns` integer nanoseconds."""
    return Header(frame_id=frame_id, stamp=stamp_ns(time_ns))


def _byte_array(values: npt.NDArray[Any]) -> array.array[int]:
    data = array.array("B")
    data.frombytes(memoryview(cast(Any, np.ascontiguousarray(values))).cast("B"))
    return data


def image(message_header: Header, pixels: npt.NDArray[Any], encoding: str | None = None) -> Image:
    """A sensor_msgs/Image of pixels [H, W] or [H, W, C] (float32 -> 32FC<C>, uint8 -> 8UC<C>,
    or the given encoding, e.g. rgb8), row-major, little-endian."""
    if pixels.ndim not in (2, 3):
        raise ValueError(f"image pixels must be [H, W] or [H, W, C], got shape {pixels.shape}")
    height, width = pixels.shape[:2]
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    if encoding is None:
        prefix = _ENCODINGS.get(pixels.dtype)
        if prefix is None:
            raise ValueError(f"no image encoding for dtype {pixels.dtype}")
        encoding = f"{prefix}{channels}"
    return Image(
        header=message_header,
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=0,
        step=width * channels * pixels.dtype.itemsize,
        data=_byte_array(pixels),
    )


def cloud(
    message_header: Header,
    xyz: npt.NDArray[np.float32],
    fields: Mapping[str, npt.NDArray[Any]] | None = None,
) -> PointCloud2:
    """An rclpy PointCloud2 of float32 x, y, z [N, 3] plus optional per-point fields."""
    message: PointCloud2 = encode(xyz, message_header, PointCloud2, PointField, fields)
    return message
