"""A real ROS 2 graph for tests: the predictor node and a client node in their own rclpy context,
spun by one executor thread, talking over DDS (loopback, the test run's own domain)."""

from __future__ import annotations

import threading
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image, PointCloud2

from pcpnet_ros.ros import messages
from pcpnet_ros.ros.client import OUTPUT_QOS, wait_for
from pcpnet_ros.ros.local_graph import local_graph
from pcpnet_ros.ros.predictor_node import PredictorNode
from pcpnet_ros.ros.topics import DEFAULT_TOPIC

__all__ = ["Graph", "ros_graph", "wait_for"]


@dataclass
class Graph:
    """The predictor, a client publishing scans, and what the client received per topic."""

    predictor: PredictorNode
    client: Any
    publisher: Any
    received: dict[str, list[Any]] = field(default_factory=lambda: defaultdict(list))
    lock: threading.Lock = field(default_factory=threading.Lock)

    def subscribe(self, message_type: type, topic: str) -> None:
        """Collect every message of `topic` in received[topic]."""

        def keep(message: Any) -> None:
            with self.lock:
                self.received[topic].append(message)

        self.client.create_subscription(message_type, topic, keep, OUTPUT_QOS)

    def subscribe_outputs(self, clouds: bool = True, ranges: bool = False) -> None:
        """Subscribe to the F cloud (and range image) topics and wait until the node sees us."""
        cloud_publishers = self.predictor.outputs.clouds if clouds else []
        range_publishers = self.predictor.outputs.ranges if ranges else []
        for publisher in cloud_publishers:
            self.subscribe(PointCloud2, publisher.topic_name)
        for publisher in range_publishers:
            self.subscribe(Image, publisher.topic_name)
        outputs = cloud_publishers + range_publishers
        assert wait_for(
            lambda: (
                self.publisher.get_subscription_count() > 0
                and all(p.get_subscription_count() for p in outputs)
            ),
            10.0,
        )

    def clear(self) -> None:
        """Forget the messages received so far (they can be large)."""
        with self.lock:
            self.received.clear()

    def count(self, topic: str) -> int:
        with self.lock:
            return len(self.received[topic])

    def messages(self, topic: str) -> list[Any]:
        with self.lock:
            return list(self.received[topic])

    def publish(self, points: Any, stamp: float, frame_id: str = "velodyne") -> None:
        """Publish one scan (x, y, z [N, 3]) on the predictor's input topic."""
        self.publisher.publish(messages.cloud(messages.header(frame_id, stamp), points))

    def publish_and_wait(self, points: Any, stamp: float, frame_id: str = "velodyne") -> None:
        """Publish one scan and wait until the predictor has buffered (or rejected) it and, when
        it completed a window, predicted that window."""
        before = self.predictor.statistics()
        self.publish(points, stamp, frame_id)

        def handled() -> bool:
            now = self.predictor.statistics()
            kinds = ("scans_buffered", "scans_rejected", "scans_duplicate")
            return sum(now[k] for k in kinds) > sum(before[k] for k in kinds)

        assert wait_for(handled, 10.0)
        if self.predictor.window.full:
            assert wait_for(
                lambda: (
                    self.predictor.statistics()["windows_predicted"] > before["windows_predicted"]
                ),
                30.0,
            )

    def last_diagnostics(self) -> dict[str, str]:
        arrays: list[DiagnosticArray] = self.messages("/diagnostics")
        return {kv.key: kv.value for kv in arrays[-1].status[0].values} if arrays else {}


@contextmanager
def ros_graph(
    model_path: Path, parameters: dict[str, Any] | None = None, topic: str = DEFAULT_TOPIC
) -> Iterator[Graph]:
    """Start the predictor (with `parameters`) and a client node; tear both down afterwards."""
    settings = {"model_path": str(model_path), **(parameters or {})}
    with local_graph(settings, "pcpnet_test_client") as (predictor, client):
        publisher = client.create_publisher(PointCloud2, topic, qos_profile_sensor_data)
        yield Graph(predictor, client, publisher)
