"""rclpy message helpers: stamps <-> seconds, images and clouds built without per-byte copies,
and the predicted range image's encoding on the wire with its decoding."""

from __future__ import annotations

import array
from collections.abc import Callable, Mapping
from typing import Any, cast

import numpy as np
import numpy.typing as npt
from builtin_interfaces.msg import Time
from sensor_msgs.msg import Image, PointCloud2, PointField
from std_msgs.msg import Header

from pcpnet_ros.pointcloud2 import encode
from pcpnet_ros.range_image import EMPTY

__all__ = [
    "cloud",
    "header",
    "header_ns",
    "image",
    "image_buffer",
    "nanoseconds",
    "range_image",
    "range_values",
    "seconds",
    "stamp",
    "stamp_ns",
]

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


def _kept_data(message_type: type) -> Callable[..., Any]:
    """A constructor of `message_type` that keeps an array.array('B') `data` as it is. The
    generated constructor copies it (`array.array('B', data)`), and so does the `data` setter
    unless the message checks its fields: then an array of type code 'B' is taken as it is. A
    needless copy, and a fresh allocation, of megabytes per message otherwise."""

    def build(**fields: Any) -> Any:
        data = fields.pop("data")
        message = message_type(check_fields=True, **fields)
        message.data = data
        return message

    return build


def image_buffer(
    message_header: Header,
    shape: tuple[int, int, int],
    dtype: npt.DTypeLike,
    encoding: str | None = None,
    reuse: Image | None = None,
) -> tuple[Image, npt.NDArray[Any]]:
    """A sensor_msgs/Image of [H, W, C] pixels of `dtype` (float32 -> 32FC<C>, uint8 -> 8UC<C>,
    or the given encoding, e.g. rgb8), row-major, little-endian, with a writable view [H, W, C]
    of its data: pixels written there (even transposed) go straight into the message. `reuse` is
    an image already published (publish serialises, so it is free again): when its layout is
    the same, it comes back with the new header; a fresh multi-megabyte buffer per message costs
    more in page faults than filling it."""
    height, width, channels = shape
    kind = np.dtype(dtype)
    if encoding is None:
        prefix = _ENCODINGS.get(kind)
        if prefix is None:
            raise ValueError(f"no image encoding for dtype {kind}")
        encoding = f"{prefix}{channels}"
    step = width * channels * kind.itemsize
    layout = (height, width, encoding, step)
    if reuse is not None and (reuse.height, reuse.width, reuse.encoding, reuse.step) == layout:
        message = reuse
        message.header = message_header
    else:
        message = _kept_data(Image)(
            header=message_header,
            height=height,
            width=width,
            encoding=encoding,
            is_bigendian=0,
            step=step,
            data=array.array("B", b"\0") * (height * step),
        )
    view = np.frombuffer(cast(Any, message.data), dtype=kind).reshape(shape)
    return message, view


def image(message_header: Header, pixels: npt.NDArray[Any], encoding: str | None = None) -> Image:
    """A sensor_msgs/Image of pixels [H, W] or [H, W, C] (see image_buffer), one copy."""
    if pixels.ndim not in (2, 3):
        raise ValueError(f"image pixels must be [H, W] or [H, W, C], got shape {pixels.shape}")
    channels = 1 if pixels.ndim == 2 else pixels.shape[2]
    message, view = image_buffer(
        message_header, (*pixels.shape[:2], channels), pixels.dtype, encoding
    )
    np.copyto(view, pixels.reshape(view.shape))
    return message


def range_image(
    message_header: Header, ranges: npt.NDArray[np.float32], kept: npt.NDArray[np.bool_]
) -> Image:
    """A predicted range image [H, W] on the wire (32FC1): the range where `kept`, 0 elsewhere
    (the core's empty value, -1, is not sent; range_values reads it back)."""
    return image(message_header, np.where(kept, ranges, np.float32(0.0)))


def range_values(message: Image) -> npt.NDArray[np.float32]:
    """The range image [H, W] of a range_image message, EMPTY (-1) where it holds no range: what
    the core's Prediction.range holds (a copy)."""
    values = np.frombuffer(cast(Any, message.data), np.float32).reshape(
        message.height, message.width
    )
    return np.where(values > 0, values, np.float32(EMPTY))


def cloud(
    message_header: Header,
    xyz: npt.NDArray[np.float32],
    fields: Mapping[str, npt.NDArray[Any]] | None = None,
) -> PointCloud2:
    """An rclpy PointCloud2 of float32 x, y, z [N, 3] plus optional per-point fields."""
    build = cast(type, _kept_data(PointCloud2))
    message: PointCloud2 = encode(xyz, message_header, build, PointField, fields)
    return message
