"""sensor_msgs/PointCloud2 <-> numpy, for rclpy and rosbags messages alike, without rclpy.

Decoding builds one numpy view over the message's byte buffer (structured dtype with the fields'
offsets, strides from point_step and row_step), so x, y, z are read without copying whenever they
are native float32. Encoding packs points into one buffer and hands it to the message class in the
form that class stores without per-byte validation (array.array for rclpy, ndarray for rosbags).
"""

from __future__ import annotations

import array
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal, Protocol, cast

import numpy as np
import numpy.typing as npt

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.scan import Scan

__all__ = [
    "DATATYPES",
    "LABEL_FIELD",
    "REMISSION_FIELD",
    "FieldSpec",
    "PointCloudError",
    "decode",
    "encode",
    "read_fields",
    "read_xyz",
    "to_scan",
]

DATATYPES: dict[int, np.dtype[Any]] = {
    1: np.dtype(np.int8),
    2: np.dtype(np.uint8),
    3: np.dtype(np.int16),
    4: np.dtype(np.uint16),
    5: np.dtype(np.int32),
    6: np.dtype(np.uint32),
    7: np.dtype(np.float32),
    8: np.dtype(np.float64),
}
"""sensor_msgs/PointField datatype constants -> numpy dtypes (little-endian)."""

_DATATYPE_OF = {dtype: code for code, dtype in DATATYPES.items()}
_XYZ = ("x", "y", "z")
REMISSION_FIELD = "intensity"
"""The field a scan's remission (4th point column) is read from."""
LABEL_FIELD = "label"
"""The field per-point SemanticKITTI labels are read from."""


class PointCloudError(PcpnetError, ValueError):
    """A PointCloud2 that cannot be decoded, or points that cannot be encoded; says why.

    `cause` names the kind of fault (e.g. "short_data", "no_z") so that a log throttled per
    cause hears every kind, whatever numbers its message carries."""

    def __init__(self, message: str, cause: str = "invalid") -> None:
        super().__init__(message)
        self.cause = cause


class _PointField(Protocol):
    name: str
    offset: int
    datatype: int
    count: int


class _Cloud(Protocol):
    height: int
    width: int
    fields: Any
    is_bigendian: bool
    point_step: int
    row_step: int
    data: Any


class _StampedCloud(_Cloud, Protocol):
    header: Any


@dataclass(frozen=True)
class FieldSpec:
    """One named field of a cloud: byte offset in the point, numpy dtype, element count."""

    name: str
    offset: int
    dtype: np.dtype[Any]
    count: int = 1


def _field_specs(cloud: _Cloud) -> list[FieldSpec]:
    specs = []
    for field in cloud.fields:
        dtype = DATATYPES.get(int(field.datatype))
        if dtype is None:
            raise PointCloudError(
                f"field {field.name!r} has unknown datatype {field.datatype}", "datatype"
            )
        count = max(int(field.count), 1)
        if field.offset < 0 or field.offset + dtype.itemsize * count > cloud.point_step:
            raise PointCloudError(
                f"field {field.name!r} (offset {field.offset}, {count} x {dtype.name}) "
                f"does not fit in point_step {cloud.point_step}",
                "field_outside_point",
            )
        specs.append(FieldSpec(field.name, int(field.offset), dtype, count))
    return specs


def _buffer(cloud: _Cloud) -> memoryview:
    data = cloud.data.reshape(-1) if isinstance(cloud.data, np.ndarray) else cloud.data
    view = memoryview(cast(Any, data))
    return view.cast("B") if view.format != "B" or view.ndim != 1 else view


@dataclass(frozen=True)
class _Layout:
    """A validated cloud layout over its byte buffer."""

    dtype: np.dtype[Any]
    buffer: memoryview
    height: int
    width: int
    point_step: int
    row_stride: int

    @property
    def rows_contiguous(self) -> bool:
        return self.height <= 1 or self.row_stride == self.width * self.point_step


def _layout(cloud: _Cloud) -> _Layout:
    height, width = int(cloud.height), int(cloud.width)
    point_step, row_step = int(cloud.point_step), int(cloud.row_step)
    if height < 0 or width < 0 or point_step <= 0:
        raise PointCloudError(
            f"bad layout: height {height}, width {width}, point_step {point_step}", "layout"
        )
    if height > 1 and row_step < width * point_step:
        raise PointCloudError(
            f"row_step {row_step} is smaller than width {width} x point_step {point_step}",
            "row_step_short",
        )
    specs = _field_specs(cloud)
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise PointCloudError(f"duplicate field names in {names}", "duplicate_fields")
    order: Literal["<", ">"] = ">" if cloud.is_bigendian else "<"
    formats = [
        (s.dtype.newbyteorder(order), (s.count,)) if s.count > 1 else s.dtype.newbyteorder(order)
        for s in specs
    ]
    offsets = [s.offset for s in specs]
    dtype = np.dtype(
        {"names": names, "formats": formats, "offsets": offsets, "itemsize": point_step}
    )
    buffer = _buffer(cloud)
    row_stride = row_step if height > 1 else width * point_step
    points_end = (height - 1) * row_stride + width * point_step if width else 0
    needed = max(height * row_step, points_end) if width else 0
    if len(buffer) < needed:
        long_rows = len(buffer) >= points_end
        raise PointCloudError(
            f"data holds {len(buffer)} bytes but the header claims {needed} "
            f"(height {height} x row_step {row_step}, width {width} x point_step {point_step}"
            f"{'; the points fit: row_step runs past the data' if long_rows else ''})",
            "row_step_long" if long_rows else "short_data",
        )
    return _Layout(dtype, buffer, height, width, point_step, row_stride)


def _records(layout: _Layout) -> npt.NDArray[np.void]:
    if not layout.height or not layout.width:
        return np.zeros((layout.height, layout.width), dtype=layout.dtype)
    return np.ndarray(
        shape=(layout.height, layout.width),
        dtype=layout.dtype,
        buffer=layout.buffer,
        strides=(layout.row_stride, layout.point_step),
    )


def decode(cloud: _Cloud) -> npt.NDArray[np.void]:
    """All points of a cloud as a structured array [height, width] viewing the message's buffer.

    Raises PointCloudError when the header's sizes and the data disagree or a field does not fit.
    """
    return _records(_layout(cloud))


def _require(fields: Mapping[str, Any], names: tuple[str, ...]) -> None:
    missing = [name for name in names if name not in fields]
    if missing:
        raise PointCloudError(
            f"cloud has no {', '.join(missing)} field (fields: {list(fields)})",
            "no_" + "_".join(missing),
        )


def _float32_columns(layout: _Layout, names: tuple[str, ...]) -> npt.NDArray[np.float32]:
    """Fields `names` of every point as float32 [height * width, len(names)]: a view of the buffer
    when they are native float32, adjacent in that order and rows unpadded, else one copy."""
    fields: Mapping[str, tuple[Any, ...]] = layout.dtype.fields or {}
    count = layout.height * layout.width
    if not count:
        return np.empty((0, len(names)), dtype=np.float32)
    first = fields[names[0]][1]
    adjacent = [fields[name][1] for name in names] == [first + 4 * i for i in range(len(names))]
    native = all(fields[name][0] == np.dtype(np.float32) for name in names)
    if adjacent and native and layout.rows_contiguous:
        return np.ndarray(
            shape=(count, len(names)),
            dtype=np.float32,
            buffer=layout.buffer,
            offset=first,
            strides=(layout.point_step, 4),
        )
    points = _records(layout).reshape(-1)
    columns = np.empty((count, len(names)), dtype=np.float32)
    for column, name in enumerate(names):
        columns[:, column] = points[name]
    return columns


def read_xyz(cloud: _Cloud) -> npt.NDArray[np.float32]:
    """x, y, z of every point as float32 [height * width, 3]; a view of the buffer when the cloud is
    native float32 with x, y, z adjacent and rows unpadded, else one copy. NaNs are kept."""
    layout = _layout(cloud)
    _require(layout.dtype.fields or {}, _XYZ)
    return _float32_columns(layout, _XYZ)


def read_fields(cloud: _Cloud, names: tuple[str, ...]) -> dict[str, npt.NDArray[Any]]:
    """Named fields as native-endian flat arrays [height * width] (copies); missing ones raise."""
    points = decode(cloud).reshape(-1)
    _require(points.dtype.fields or {}, names)
    return {name: points[name].astype(points[name].dtype.newbyteorder("=")) for name in names}


def to_scan(
    cloud: _StampedCloud,
    *,
    intensity: bool = True,
    pose: npt.NDArray[np.float64] | None = None,
) -> Scan:
    """The Scan of a cloud (rclpy or rosbags message), its layout checked once: points x, y, z
    plus `intensity` when asked for and present (float32 [N, 3 or 4], a view of the buffer where
    the fields allow, see read_xyz), labels from a `label` field (uint32), stamp and frame from
    the header. Raises PointCloudError (its `cause` says which fault)."""
    layout = _layout(cloud)
    fields: Mapping[str, tuple[Any, ...]] = layout.dtype.fields or {}
    _require(fields, _XYZ)
    names = (*_XYZ, REMISSION_FIELD) if intensity and REMISSION_FIELD in fields else _XYZ
    labels = None
    if LABEL_FIELD in fields:
        kind = fields[LABEL_FIELD][0]
        if kind.kind not in "ui":
            raise PointCloudError(f"label field is {kind.newbyteorder('=')}", "label_type")
        labels = _records(layout).reshape(-1)[LABEL_FIELD].astype(np.uint32)
    stamp = cloud.header.stamp
    return Scan(
        int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec),
        str(cloud.header.frame_id),
        _float32_columns(layout, names),
        labels,
        pose,
    )


def _packed_dtype(
    fields: Mapping[str, npt.NDArray[Any]],
) -> tuple[np.dtype[Any], list[FieldSpec]]:
    specs = [FieldSpec(name, 4 * i, np.dtype(np.float32)) for i, name in enumerate(_XYZ)]
    offset = 12
    for name, values in fields.items():
        dtype = np.dtype(values.dtype).newbyteorder("=")
        if dtype not in _DATATYPE_OF:
            raise PointCloudError(f"field {name!r}: dtype {values.dtype} has no PointField type")
        offset += -offset % dtype.itemsize
        specs.append(FieldSpec(name, offset, dtype))
        offset += dtype.itemsize
    offset += -offset % 4
    dtype = np.dtype(
        {
            "names": [s.name for s in specs],
            "formats": [s.dtype for s in specs],
            "offsets": [s.offset for s in specs],
            "itemsize": offset,
        }
    )
    return dtype, specs


def encode(
    xyz: npt.ArrayLike,
    header: Any,
    cloud_type: type,
    field_type: type,
    fields: Mapping[str, npt.ArrayLike] | None = None,
) -> Any:
    """A PointCloud2 of `cloud_type` (rclpy's or a rosbags typestore's) holding float32 x, y, z
    [N, 3] plus optional per-point fields, unorganized (height 1), little-endian."""
    points = np.asarray(xyz)
    if points.ndim != 2 or points.shape[1] != 3:
        raise PointCloudError(f"xyz must be [N, 3], got shape {points.shape}")
    extra = {name: np.asarray(values) for name, values in (fields or {}).items()}
    for name, values in extra.items():
        if name in _XYZ:
            raise PointCloudError(f"field {name!r} clashes with the x, y, z fields")
        if values.shape != (len(points),):
            raise PointCloudError(f"field {name!r} has shape {values.shape}, need ({len(points)},)")
    if extra:
        dtype, specs = _packed_dtype(extra)
        packed = np.empty(len(points), dtype=dtype)
        for column, name in enumerate(_XYZ):
            packed[name] = points[:, column]
        for name, values in extra.items():
            packed[name] = values
        raw = packed.view(np.uint8).reshape(-1)
        point_step = dtype.itemsize
    else:
        specs = [FieldSpec(name, 4 * i, np.dtype(np.float32)) for i, name in enumerate(_XYZ)]
        raw = np.ascontiguousarray(points, dtype=np.float32).view(np.uint8).reshape(-1)
        point_step = 12
    if sys.byteorder != "little":
        raise PointCloudError("encoding on a big-endian host is not supported")
    point_fields = [
        field_type(name=s.name, offset=s.offset, datatype=_DATATYPE_OF[s.dtype], count=1)
        for s in specs
    ]
    if hasattr(cloud_type, "__msgtype__"):
        data: Any = raw
    else:
        data = array.array("B")
        data.frombytes(memoryview(cast(Any, raw)))
    return cloud_type(
        header=header,
        height=1,
        width=len(points),
        fields=point_fields,
        is_bigendian=False,
        point_step=point_step,
        row_step=point_step * len(points),
        data=data,
        is_dense=bool(np.isfinite(points).all()),
    )
