"""PointCloud2 codec on real rclpy and rosbags messages: layouts, endianness, padding, errors."""

from __future__ import annotations

import array
from pathlib import Path

import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from pcpnet_ros.pointcloud2 import (
    PointCloudError,
    decode,
    encode,
    read_fields,
    read_xyz,
    to_scan,
)

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
BAG_CLOUD = TYPESTORE.types["sensor_msgs/msg/PointCloud2"]
BAG_FIELD = TYPESTORE.types["sensor_msgs/msg/PointField"]
BAG_HEADER = TYPESTORE.types["std_msgs/msg/Header"]
BAG_TIME = TYPESTORE.types["builtin_interfaces/msg/Time"]
FLOAT32, FLOAT64, UINT16, UINT8 = 7, 8, 4, 2


@pytest.fixture(scope="module")
def scan(shared_dir: Path) -> np.ndarray:
    path = shared_dir / "data" / "kitti_sample" / "sequences" / "91" / "velodyne" / "000000.bin"
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def _rclpy_cloud(
    records: np.ndarray, fields: list[tuple[str, int, int]], height: int, row_step: int, big: bool
) -> PointCloud2:
    """A hand-made rclpy cloud over raw bytes `records` (already laid out)."""
    message = PointCloud2()
    message.header = Header(frame_id="lidar")
    message.height = height
    message.width = records.shape[1] if records.ndim > 1 else records.shape[0]
    message.fields = [PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in fields]
    message.is_bigendian = big
    message.point_step = records.dtype.itemsize
    message.row_step = row_step
    data = array.array("B")
    data.frombytes(records.tobytes())
    message.data = data
    return message


def test_rclpy_round_trip_is_zero_copy_for_native_float32(scan):
    message = encode(
        scan[:, :3], Header(frame_id="velodyne"), PointCloud2, PointField, {"intensity": scan[:, 3]}
    )
    assert isinstance(message.data, array.array)
    assert [f.name for f in message.fields] == ["x", "y", "z", "intensity"]
    xyz = read_xyz(message)
    np.testing.assert_array_equal(xyz, scan[:, :3])
    # A view of the message's buffer: writing through the message is seen by the view.
    message.data[0:4] = array.array("B", np.float32(123.5).tobytes())
    assert xyz[0, 0] == np.float32(123.5)
    np.testing.assert_array_equal(read_fields(message, ("intensity",))["intensity"], scan[:, 3])


def test_rosbags_round_trip_through_cdr(scan):
    header = BAG_HEADER(stamp=BAG_TIME(sec=5, nanosec=6), frame_id="velodyne")
    ring = (np.arange(len(scan)) % 64).astype(np.uint16)
    message = encode(
        scan[:, :3], header, BAG_CLOUD, BAG_FIELD, {"intensity": scan[:, 3], "ring": ring}
    )
    assert isinstance(message.data, np.ndarray)
    raw = TYPESTORE.serialize_cdr(message, BAG_CLOUD.__msgtype__)
    back = TYPESTORE.deserialize_cdr(raw, BAG_CLOUD.__msgtype__)
    np.testing.assert_array_equal(read_xyz(back), scan[:, :3])
    fields = read_fields(back, ("intensity", "ring"))
    np.testing.assert_array_equal(fields["ring"], ring)
    assert fields["ring"].dtype == np.uint16


def test_fields_at_odd_offsets_with_padding_and_float64():
    dtype = np.dtype(
        {
            "names": ["ring", "z", "x", "y"],
            "formats": ["<u2", "<f8", "<f8", "<f8"],
            "offsets": [0, 4, 12, 20],
            "itemsize": 40,
        }
    )
    records = np.zeros(7, dtype=dtype)
    records["x"], records["y"], records["z"] = np.arange(7), -np.arange(7), 0.5
    message = _rclpy_cloud(
        records,
        [("ring", 0, UINT16), ("z", 4, FLOAT64), ("x", 12, FLOAT64), ("y", 20, FLOAT64)],
        height=1,
        row_step=40 * 7,
        big=False,
    )
    xyz = read_xyz(message)
    assert xyz.dtype == np.float32
    np.testing.assert_array_equal(xyz, np.stack([np.arange(7), -np.arange(7), np.full(7, 0.5)], 1))


def test_big_endian_cloud():
    dtype = np.dtype(
        {"names": ["x", "y", "z"], "formats": [">f4"] * 3, "offsets": [0, 4, 8], "itemsize": 16}
    )
    records = np.zeros(5, dtype=dtype)
    records["x"], records["y"], records["z"] = np.arange(5), 2.0, -3.0
    message = _rclpy_cloud(
        records, [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32)], 1, 80, big=True
    )
    np.testing.assert_array_equal(read_xyz(message)[:, 0], np.arange(5))
    np.testing.assert_array_equal(read_xyz(message)[:, 2], -3.0)


def test_organized_cloud_with_row_padding():
    height, width, point_step, row_step = 4, 3, 16, 16 * 3 + 8
    raw = np.zeros(height * row_step, dtype=np.uint8)
    expected = np.arange(height * width * 3, dtype=np.float32).reshape(height, width, 3)
    for row in range(height):
        block = np.zeros((width, 4), np.float32)
        block[:, :3] = expected[row]
        raw[row * row_step : row * row_step + width * point_step] = block.view(np.uint8).reshape(-1)
    message = _rclpy_cloud(
        raw.reshape(1, -1),
        [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32)],
        height,
        row_step,
        big=False,
    )
    message.width, message.point_step = width, point_step
    assert decode(message).shape == (height, width)
    np.testing.assert_array_equal(read_xyz(message), expected.reshape(-1, 3))


def test_organized_cloud_without_padding_stays_a_view():
    points = np.arange(2 * 5 * 3, dtype=np.float32).reshape(10, 3)
    message = encode(points, Header(), PointCloud2, PointField)
    message.height, message.width = 2, 5
    message.row_step = 5 * 12
    xyz = read_xyz(message)
    np.testing.assert_array_equal(xyz, points)
    assert not xyz.flags.owndata


def test_nan_points_are_kept_for_the_projection_to_drop():
    points = np.array([[1, 2, 3], [np.nan, np.nan, np.nan]], np.float32)
    message = encode(points, Header(), PointCloud2, PointField)
    assert not message.is_dense
    assert np.isnan(read_xyz(message)[1]).all()


def test_empty_cloud_decodes_to_nothing():
    message = encode(np.zeros((0, 3), np.float32), Header(), PointCloud2, PointField)
    assert read_xyz(message).shape == (0, 3)
    with pytest.raises(PointCloudError, match="bad layout"):
        read_xyz(PointCloud2())  # a default message: no fields, point_step 0


def test_cloud_without_xyz_is_a_clear_error():
    records = np.zeros(3, dtype=np.dtype([("intensity", "<f4")]))
    message = _rclpy_cloud(records, [("intensity", 0, FLOAT32)], 1, 12, big=False)
    with pytest.raises(PointCloudError, match="no x, y, z field"):
        read_xyz(message)


def test_data_shorter_than_the_header_claims_is_a_clear_error(scan):
    message = encode(scan[:100, :3], Header(), PointCloud2, PointField)
    message.data = message.data[:-1]
    with pytest.raises(PointCloudError, match="data holds 1199 bytes but the header claims 1200"):
        read_xyz(message)
    message = encode(scan[:100, :3], Header(), PointCloud2, PointField)
    message.height, message.width = 3, 100
    with pytest.raises(PointCloudError, match="header claims"):
        read_xyz(message)


@pytest.mark.parametrize(
    ("mutate", "message_text"),
    [
        (lambda m: setattr(m, "point_step", 8), "does not fit in point_step 8"),
        (lambda m: setattr(m, "point_step", 0), "bad layout"),
        (
            lambda m: m.fields.__setitem__(0, PointField(name="x", offset=0, datatype=42, count=1)),
            "unknown datatype 42",
        ),
        (
            lambda m: m.fields.__setitem__(
                1, PointField(name="x", offset=4, datatype=FLOAT32, count=1)
            ),
            "duplicate field",
        ),
        (
            lambda m: (
                setattr(m, "height", 2),
                setattr(m, "width", 50),
                setattr(m, "row_step", 10),
            ),
            "row_step 10 is smaller",
        ),
    ],
)
def test_malformed_layouts_raise_point_cloud_error(scan, mutate, message_text):
    message = encode(scan[:100, :3], Header(), PointCloud2, PointField)
    mutate(message)
    with pytest.raises(PointCloudError, match=message_text):
        read_xyz(message)


def test_encode_rejects_bad_input():
    with pytest.raises(PointCloudError, match="xyz must be"):
        encode(np.zeros((4, 2)), Header(), PointCloud2, PointField)
    with pytest.raises(PointCloudError, match="has shape"):
        encode(np.zeros((4, 3)), Header(), PointCloud2, PointField, {"label": np.zeros(3)})
    with pytest.raises(PointCloudError, match="clashes"):
        encode(np.zeros((4, 3)), Header(), PointCloud2, PointField, {"x": np.zeros(4)})
    with pytest.raises(PointCloudError, match="no PointField type"):
        encode(
            np.zeros((4, 3)), Header(), PointCloud2, PointField, {"c": np.zeros(4, np.complex64)}
        )


def test_encoded_fields_are_aligned_and_typed():
    points = np.zeros((6, 3), np.float32)
    message = encode(
        points,
        Header(),
        PointCloud2,
        PointField,
        {"label": np.arange(6, dtype=np.uint8), "probability": np.full(6, 0.25, np.float32)},
    )
    layout = {f.name: (f.offset, f.datatype) for f in message.fields}
    assert layout == {
        "x": (0, 7),
        "y": (4, 7),
        "z": (8, 7),
        "label": (12, UINT8),
        "probability": (16, 7),
    }
    assert message.point_step == 20
    assert message.row_step == 120
    np.testing.assert_array_equal(read_fields(message, ("probability",))["probability"], 0.25)


def test_to_scan_reads_points_intensity_labels_stamp_and_frame_once(scan):
    """The one PointCloud2 -> Scan of the node and the bag source, on both message kinds."""
    labels = np.arange(len(scan), dtype=np.uint32) % 260
    for cloud_type, field_type, header in (
        (PointCloud2, PointField, Header(frame_id="velodyne")),
        (BAG_CLOUD, BAG_FIELD, BAG_HEADER(stamp=BAG_TIME(sec=0, nanosec=0), frame_id="velodyne")),
    ):
        header.stamp.sec, header.stamp.nanosec = 1_700_000_000, 123_456_789
        message = encode(
            scan[:, :3], header, cloud_type, field_type,
            {"intensity": scan[:, 3], "label": labels},
        )  # fmt: skip
        result = to_scan(message)
        assert (result.stamp_ns, result.frame_id) == (1_700_000_000_123_456_789, "velodyne")
        np.testing.assert_array_equal(result.points, scan)
        assert not result.points.flags.owndata  # x, y, z, intensity adjacent: a view
        np.testing.assert_array_equal(result.labels, labels)
        assert result.labels is not None and result.labels.dtype == np.uint32
        xyz_only = to_scan(message, intensity=False)
        assert xyz_only.points.shape == (len(scan), 3)
        np.testing.assert_array_equal(xyz_only.points, scan[:, :3])


def test_to_scan_converts_other_layouts_and_refuses_float_labels():
    dtype = np.dtype({"names": ["intensity", "x", "y", "z"], "offsets": [0, 4, 12, 20],
                      "formats": [">u2", ">f8", ">f8", ">f8"], "itemsize": 32})  # fmt: skip
    records = np.zeros(4, dtype)
    records["x"], records["intensity"] = np.arange(4), [10, 20, 30, 40]
    fields = [("intensity", 0, UINT16), ("x", 4, FLOAT64), ("y", 12, FLOAT64), ("z", 20, FLOAT64)]
    message = _rclpy_cloud(records, fields, 1, 32 * 4, big=True)
    points = to_scan(message).points
    assert points.dtype == np.float32 and points.shape == (4, 4)
    np.testing.assert_array_equal(points[:, 0], np.arange(4))
    np.testing.assert_array_equal(points[:, 3], [10, 20, 30, 40])
    labelled = encode(np.zeros((3, 3)), Header(), PointCloud2, PointField,
                      {"label": np.zeros(3, np.float32)})  # fmt: skip
    with pytest.raises(PointCloudError, match="label field is float32") as raised:
        to_scan(labelled)
    assert raised.value.cause == "label_type"


@pytest.mark.parametrize(
    ("fields", "data", "height", "row_step", "cause"),
    [
        ([("X", 0, FLOAT32), ("Y", 4, FLOAT32), ("Z", 8, FLOAT32)], 120, 1, 120, "no_x_y_z"),
        ([("x", 0, FLOAT32), ("y", 4, FLOAT32)], 120, 1, 120, "no_z"),
        ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32)], 119, 1, 120, "short_data"),
        ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32)], 120, 1, 121, "row_step_long"),
        ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32)], 240, 2, 8, "row_step_short"),
        ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, 99)], 120, 1, 120, "datatype"),
        ([("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 10, FLOAT32)], 120, 1, 120,
         "field_outside_point"),
    ],
)  # fmt: skip
def test_every_malformed_kind_has_a_cause_of_its_own(fields, data, height, row_step, cause):
    """What a log throttled per cause keys on: two kinds never share a cause."""
    message = _rclpy_cloud(np.zeros(data, np.uint8), fields, height, row_step, big=False)
    message.width, message.point_step = 10, 12
    with pytest.raises(PointCloudError) as raised:
        to_scan(message)
    assert raised.value.cause == cause, str(raised.value)
