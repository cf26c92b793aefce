"""End-to-end latency of the predictor node over real DDS, model time subtracted.

The figure is the node's own: from a scan's arrival in the subscription callback to the
publication of its F-th output, minus the model's forward pass, for real 125k-point scans, with a
subscriber on every cloud topic (and, in a second run, on every range-image topic as well). The
model keeps every pixel (the worst case for the clouds: 131,072 points per step).
"""

from __future__ import annotations

import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from pcpnet_ros.model.config import PCPNetConfig


def dense_model(folder: Path, config: PCPNetConfig | None = None, name: str = "dense") -> Path:
    """A seeded random PCPNet export (small configuration unless `config`) whose mask keeps every
    pixel: the worst case for the node's output path."""
    import torch

    from pcpnet_ros.model.config import SMALL
    from pcpnet_ros.model.export import export_model
    from pcpnet_ros.model.pcpnet import PCPNet

    torch.manual_seed(0)
    model = PCPNet(config or SMALL).eval()
    with torch.no_grad():
        model.output_layer.conv.bias[1] += 3.0
    path = folder / f"{name}.pt"
    export_model(model, {"source": "random", "seed": 0, "trained": False}, path, log=lambda _: None)
    return path


def _run(
    model: Path, scans: Sequence[npt.NDArray[np.float32]], windows: int, range_images: bool
) -> dict[str, Any]:
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import Image, PointCloud2

    from pcpnet_ros.ros import messages
    from pcpnet_ros.ros.local_graph import OUTPUT_QOS, connected, local_graph, wait_for
    from pcpnet_ros.ros.predictor_node import DEFAULT_TOPIC

    received = [0]

    def count(_: object) -> None:
        received[0] += 1

    with local_graph({"model_path": str(model)}, "pcpnet_benchmark") as (node, client):
        typed = [(PointCloud2, p) for p in node.cloud_publishers]
        typed += [(Image, p) for p in node.range_publishers] if range_images else []
        for message_type, output in typed:
            client.create_subscription(message_type, output.topic_name, count, OUTPUT_QOS)
        outputs = [output for _, output in typed]
        publisher = client.create_publisher(PointCloud2, DEFAULT_TOPIC, qos_profile_sensor_data)
        connected(publisher, outputs, 10.0)
        past = node.window.past_steps
        for number in range(past - 1 + windows):
            expected = max(0, number - past + 2) * len(outputs)
            header = messages.header("velodyne", 0.1 * number)
            publisher.publish(messages.cloud(header, scans[number % len(scans)]))
            wait_for(lambda e=expected: received[0] >= e, 30.0)
        return node.statistics()


def node_timings(scans: Sequence[npt.NDArray[np.float32]], windows: int = 20) -> list[str]:
    """Printable rows: callback-to-F-th-output latency minus model time, two output sets."""
    rows = [f"node end-to-end, {len(scans[0])}-point scans, {windows} windows, dense model"]
    with tempfile.TemporaryDirectory() as folder:
        model = dense_model(Path(folder))
        for range_images, label in ((False, "clouds"), (True, "clouds + range images")):
            result = _run(model, scans, windows, range_images)
            rows.append(
                f"  {label:<24} end-to-end minus model {result['overhead_ms']:7.1f} ms   "
                f"(model {result['inference_ms']:.1f} ms, projection {result['projection_ms']:.1f}"
                f" ms, dropped {result['windows_dropped']}, median of last 50)"
            )
    rows.append("  semantic outputs: not available yet (no semantic model in this version)")
    return rows
