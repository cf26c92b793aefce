"""Thousands of malformed and random clouds between valid scans: the node keeps predicting, counts
every bad cloud under the right reason, and its memory stays bounded."""

from __future__ import annotations

import array
import collections
from pathlib import Path

import numpy as np
import psutil
import pytest
from rcl_interfaces.msg import Log
from rclpy.qos import QoSProfile
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from pcpnet_ros.ros import messages
from pcpnet_ros.sources.kitti import KittiSequence

from ros_harness import ros_graph, wait_for

FLOAT32, FLOAT64, UINT8 = 7, 8, 2


def _cloud(
    fields: list[tuple[str, int, int]],
    data: bytes,
    width: int,
    point_step: int,
    height: int = 1,
    row_step: int | None = None,
    big_endian: bool = False,
) -> PointCloud2:
    message = PointCloud2(header=Header(frame_id="velodyne"))
    message.fields = [PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in fields]
    message.height, message.width, message.point_step = height, width, point_step
    message.row_step = point_step * width if row_step is None else row_step
    message.is_bigendian = big_endian
    buffer = array.array("B")
    buffer.frombytes(data)
    message.data = buffer
    return message


XYZ = [("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32)]


MALFORMED_LOGS = {
    0: "x point_step 12)",  # data short of the points: the message ends there
    1: "cloud has no z field",
    2: "does not fit in point_step",
    3: "unknown datatype",
    4: "is smaller than width",
    7: "row_step runs past the data",
    8: "cloud has no x, y, z field",
}
"""Per malformed kind, the text its rejection warning carries: each is its own cause."""


def _bad_cloud(rng: np.random.Generator) -> tuple[PointCloud2, str, int]:
    """One invalid cloud, the rejection reason the node must count it under, and its kind."""
    kind = int(rng.integers(9))
    count = int(rng.integers(1, 400))
    points = rng.normal(0, 20, (count, 3)).astype(np.float32)
    raw = points.tobytes()
    if kind == 0:  # data shorter than the header claims
        return _cloud(XYZ, raw[: int(rng.integers(0, len(raw)))], count, 12), "malformed", kind
    if kind == 1:  # no z field
        return _cloud(XYZ[:2], raw, count, 12), "malformed", kind
    if kind == 2:  # a field beyond point_step
        return _cloud([*XYZ[:2], ("z", 10, FLOAT32)], raw, count, 12), "malformed", kind
    if kind == 3:  # unknown datatype
        return _cloud([*XYZ[:2], ("z", 8, 99)], raw, count, 12), "malformed", kind
    if kind == 4:  # organized with a row_step smaller than a row
        return _cloud(XYZ, raw * 2, count, 12, height=2, row_step=8), "malformed", kind
    if kind == 5:  # empty
        return _cloud(XYZ, b"", 0, 12), "empty", kind
    if kind == 6:  # only NaN / inf / zero points
        junk = np.full((count, 3), np.nan, np.float32)
        junk[::3] = np.inf
        junk[1::3] = 0.0
        return _cloud(XYZ, junk.tobytes(), count, 12), "no_valid_points", kind
    if kind == 7:  # random bytes, row_step one byte beyond the data
        random_bytes = rng.integers(0, 256, 16 * count, dtype=np.uint8).tobytes()
        return _cloud(XYZ, random_bytes, count, 16, row_step=16 * count + 1), "malformed", kind
    upper = [(name.upper(), offset, datatype) for name, offset, datatype in XYZ]
    return _cloud(upper, raw, count, 12), "malformed", kind


def _valid_variant(points: np.ndarray, variant: int, stamp: float) -> PointCloud2:
    """The same scan in another valid layout: plain, big-endian float64 with padding, organized."""
    header = messages.header("velodyne", stamp)
    if variant == 0:
        return messages.cloud(header, points)
    if variant == 1:
        dtype = np.dtype({"names": ["i", "x", "y", "z"], "formats": ["u1", ">f8", ">f8", ">f8"],
                          "offsets": [0, 4, 12, 20], "itemsize": 32})  # fmt: skip
        records = np.zeros(len(points), dtype)
        records["x"], records["y"], records["z"] = points.T
        fields = [("i", 0, UINT8), ("x", 4, FLOAT64), ("y", 12, FLOAT64), ("z", 20, FLOAT64)]
        message = _cloud(fields, records.tobytes(), len(points), 32, big_endian=True)
    else:
        usable = len(points) // 4 * 4
        rows = np.zeros((4, usable // 4 + 2, 4), np.float32)  # 2 padding points per row
        rows[:, : usable // 4, :3] = points[:usable].reshape(4, -1, 3)
        message = _cloud(XYZ, rows.tobytes(), usable // 4, 16, height=4,
                         row_step=(usable // 4 + 2) * 16)  # fmt: skip
    message.header = header
    return message


def test_fuzzed_stream(visible_model: Path, shared_dir: Path):
    """Every bad cloud counted under its reason, every malformed kind in the log (the throttle
    is per cause: one kind never hides another), predictions go on, memory stays bounded."""
    rng = np.random.default_rng(7)
    sequence = KittiSequence(shared_dir / "data" / "kitti_sample", "91")
    scans = [scan.points[:, :3] for scan in sequence]
    expected: collections.Counter[str] = collections.Counter()
    valid_sent = 0
    process = psutil.Process()
    kinds: set[int] = set()
    with ros_graph(visible_model) as graph:
        logs: list[str] = []
        graph.client.create_subscription(
            Log, "/rosout", lambda m: logs.append(m.msg), QoSProfile(depth=1000)
        )
        graph.subscribe_outputs()
        baseline_rss = None
        for round_number in range(3):
            for number, points in enumerate(scans):
                for _ in range(100):
                    bad, reason, kind = _bad_cloud(rng)
                    kinds.add(kind)
                    received = graph.predictor.statistics()["scans_received"]
                    graph.publisher.publish(bad)
                    expected[reason] += 1
                    assert wait_for(
                        lambda r=received: graph.predictor.statistics()["scans_received"] > r, 5.0
                    )
                stamp = 100.0 * round_number + 0.1 * number
                received = graph.predictor.statistics()["scans_received"]
                graph.publisher.publish(_valid_variant(points, valid_sent % 3, stamp))
                valid_sent += 1
                assert wait_for(
                    lambda r=received: graph.predictor.statistics()["scans_received"] > r, 10.0
                )
            graph.clear()
            if baseline_rss is None:
                baseline_rss = process.memory_info().rss
        statistics = graph.predictor.statistics()
        assert wait_for(
            lambda: (
                (s := graph.predictor.statistics())["windows_predicted"] + s["windows_dropped"]
                == 3 * (len(scans) - 4)
            ),
            30.0,
        )
        statistics = graph.predictor.statistics()
        assert statistics["scans_received"] == valid_sent + sum(expected.values())
        # a starved intake drops its oldest queued clouds (counted, a cause it names): bad ones
        # here, sent 100 at a time (a dropped valid scan would have cost a window above)
        dropped = statistics["scans_dropped_busy"]
        assert statistics["scans_rejected"] + dropped == sum(expected.values())
        for reason, count in expected.items():
            assert count - dropped <= statistics[f"rejected_{reason}"] <= count, reason
        assert statistics["reset_paused"] == 2  # each new round starts 100 s later
        assert statistics["scans_lost"] == 0
        assert statistics["windows_predicted"] >= 3
        assert statistics["windows_failed"] == 0
        # after round 1, the rounds' 2020 clouds (up to 2 MB each) must not stay: the heap keeps
        # freed blocks (memory.keep_freed_memory), so its size varies by tens of MB run to run
        # (50-71 MB seen on the Zen 3), while keeping one cloud in 20 would add 200 MB
        growth_mb = (process.memory_info().rss - baseline_rss) / 2**20
        assert growth_mb < 120, f"memory grew by {growth_mb:.0f} MB"
        assert kinds >= set(MALFORMED_LOGS)
        rejected = [line for line in list(logs) if line.startswith("rejected a cloud (malformed)")]
        for kind, text in MALFORMED_LOGS.items():
            assert any(text in line for line in rejected), (kind, text, rejected)


@pytest.mark.parametrize("variant", [1, 2])
def test_valid_layout_variants_predict_like_the_plain_cloud(visible_model, shared_dir, variant):
    sequence = KittiSequence(shared_dir / "data" / "kitti_sample", "91")
    scans = [scan.points[:, :3] for scan in sequence][:5]
    results = []
    for layout in (0, variant):
        with ros_graph(visible_model) as graph:
            graph.subscribe_outputs()
            for number, points in enumerate(scans):
                usable = len(points) // 4 * 4 if variant == 2 else len(points)
                received = graph.predictor.statistics()["scans_received"]
                graph.publisher.publish(_valid_variant(points[:usable], layout, 0.1 * number))
                assert wait_for(
                    lambda r=received: graph.predictor.statistics()["scans_received"] > r, 10.0
                )
            assert wait_for(lambda: graph.count("/pcpnet/future_cloud_t1") == 1, 20.0)
            results.append(
                np.frombuffer(graph.messages("/pcpnet/future_cloud_t1")[0].data, np.uint8)
            )
    np.testing.assert_array_equal(results[0], results[1])
