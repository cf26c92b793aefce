"""The one DDS client of a running predictor: publishes scans to it and collects what it publishes.

The demo, `benchmark node` (in one process and across processes) and the tests talk to the node
through it. Outputs are kept per step with their stamp and the wall-clock time they arrived, so a
consumer can match them to windows (`by_window`) and measure latency across processes.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.qos import QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
from sensor_msgs.msg import Image, PointCloud2

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.pointcloud2 import read_xyz
from pcpnet_ros.ros import messages
from pcpnet_ros.ros.topics import DEFAULT_TOPIC, OUTPUT_NAMESPACE

__all__ = ["OUTPUT_QOS", "ClientTimeoutError", "Output", "PredictorClient", "wait_for"]

OUTPUT_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
"""Subscriber profile that matches the predictor's reliable outputs."""

DIAGNOSTICS_NAME = "pcpnet_ros: predictor"


class ClientTimeoutError(PcpnetError, TimeoutError):
    """The predictor did not answer in time; the message says what was awaited."""


def wait_for(condition: Callable[[], bool], timeout: float, step: float = 0.001) -> bool:
    """Poll `condition` until it holds or `timeout` seconds passed; returns its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(step)
    return condition()


@dataclass(frozen=True)
class Output:
    """One predicted step as received: its stamp, when it arrived (wall clock, ns), its size, and
    the points [N, 3] or range image [H, W] when the client keeps them."""

    stamp_ns: int
    received_ns: int
    size: int
    values: npt.NDArray[np.float32] | None = None

    def kept(self) -> npt.NDArray[np.float32]:
        """The points or image (the client was made with keep=True)."""
        if self.values is None:
            raise ValueError("this output was not kept: make the client with keep=True")
        return self.values


@dataclass
class _Received:
    clouds: dict[int, list[Output]] = field(default_factory=dict)
    ranges: dict[int, list[Output]] = field(default_factory=dict)
    semantics: dict[int, list[Output]] = field(default_factory=dict)
    labels: dict[int, list[Output]] = field(default_factory=dict)
    diagnostics: dict[str, str] = field(default_factory=dict)
    statuses: set[tuple[int, str]] = field(default_factory=set)

    def kind(self, name: str) -> dict[int, list[Output]]:
        """The outputs of one kind: clouds, ranges, semantics or labels."""
        outputs: dict[int, list[Output]] = getattr(self, name)
        return outputs


class PredictorClient:
    """Subscriptions to a predictor's outputs (steps 1..F, or only `steps`; `semantics`: its
    probability and label images too) and a scan publisher (unless `input_topic` is None) on a
    node of the caller's; `keep` keeps the points and range images."""

    def __init__(
        self,
        node: Node,
        future_steps: int = 5,
        *,
        steps: Sequence[int] | None = None,
        clouds: bool = True,
        ranges: bool = False,
        semantics: bool = False,
        keep: bool = False,
        input_topic: str | None = DEFAULT_TOPIC,
        namespace: str = "",
    ) -> None:
        self.node = node
        self.steps = list(steps or range(1, future_steps + 1))
        self.keep = keep
        self.semantics = semantics
        self._lock = threading.Lock()
        self._received = _Received()
        self.topics: list[str] = []
        prefix = f"{namespace.rstrip('/')}/{OUTPUT_NAMESPACE}"
        for k in self.steps if clouds else ():
            self._subscribe(PointCloud2, f"{prefix}/future_cloud_t{k}", self._received.clouds, k)
        for k in self.steps if ranges else ():
            self._subscribe(Image, f"{prefix}/future_range_t{k}", self._received.ranges, k)
        for k in self.steps if semantics else ():
            self._subscribe(Image, f"{prefix}/future_semantics_t{k}", self._received.semantics, k)
            self._subscribe(Image, f"{prefix}/future_labels_t{k}", self._received.labels, k)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 10)
        self.publisher = (
            node.create_publisher(PointCloud2, input_topic, qos_profile_sensor_data)
            if input_topic is not None
            else None
        )

    def _subscribe(self, kind: type, topic: str, into: dict[int, list[Output]], step: int) -> None:
        into[step] = []
        self.topics.append(topic)

        def keep(message: Any) -> None:
            received = time.time_ns()
            values = None
            if self.keep and isinstance(message, PointCloud2):
                values = read_xyz(message).copy()
            elif self.keep and message.encoding == "32FC1":
                shape = (message.height, message.width)
                values = np.frombuffer(message.data, np.float32).reshape(shape).copy()
            size = int(message.width) * int(message.height)
            output = Output(messages.nanoseconds(message.header.stamp), received, size, values)
            with self._lock:
                into[step].append(output)

        self.node.create_subscription(kind, topic, keep, OUTPUT_QOS)

    def _on_diagnostics(self, message: DiagnosticArray) -> None:
        for status in message.status:
            if status.name == DIAGNOSTICS_NAME:
                values = {v.key: v.value for v in status.values}
                values["level"] = str(int.from_bytes(bytes(status.level), "little"))
                values["message"] = status.message
                with self._lock:
                    self._received.diagnostics = values
                    self._received.statuses.add((int(values["level"]), status.message))

    def wait_connected(self, timeout: float) -> None:
        """Wait until the predictor publishes every subscribed output and, when this client
        publishes, subscribes to its scans, and its /diagnostics reach this client (the
        predictor's side of the discovery has seen this node); ClientTimeoutError otherwise."""

        def connected() -> bool:
            outputs = all(self.node.count_publishers(topic) for topic in self.topics)
            scans = self.publisher is None or self.publisher.get_subscription_count() > 0
            return outputs and scans

        if not wait_for(connected, timeout, 0.01):
            raise ClientTimeoutError(f"no predictor matched {self.topics} within {timeout:.0f} s")
        time.sleep(0.5)  # discovery is not symmetric: let the predictor's side match us too
        if not wait_for(lambda: bool(self.diagnostics()), timeout, 0.01):  # it has, for one
            raise ClientTimeoutError(f"no /diagnostics from the predictor within {timeout:.0f} s")

    def publish(self, points: npt.NDArray[np.float32], stamp_ns: int, frame_id: str) -> None:
        """Publish one scan (x, y, z [N, 3]) on the predictor's input topic."""
        if self.publisher is None:
            raise ValueError("this client was made without an input topic")
        header = messages.header_ns(frame_id, stamp_ns)
        self.publisher.publish(messages.cloud(header, np.ascontiguousarray(points[:, :3])))

    def clouds(self, step: int) -> list[Output]:
        """The clouds of step `step` (1..F) received so far."""
        with self._lock:
            return list(self._received.clouds.get(step, []))

    def ranges(self, step: int) -> list[Output]:
        """The range images of step `step` (1..F) received so far."""
        with self._lock:
            return list(self._received.ranges.get(step, []))

    def labels(self, step: int) -> list[Output]:
        """The label images of step `step` (1..F) received so far."""
        with self._lock:
            return list(self._received.labels.get(step, []))

    def diagnostics(self) -> dict[str, str]:
        """The predictor's last /diagnostics values (empty before the first)."""
        with self._lock:
            return dict(self._received.diagnostics)

    def statuses(self) -> set[tuple[int, str]]:
        """Every (level, message) the predictor's /diagnostics reported so far: a status that
        held for a while, even if the last one says otherwise."""
        with self._lock:
            return set(self._received.statuses)

    def by_window(self, period_ns: int, kind: str = "clouds") -> dict[int, dict[int, Output]]:
        """Outputs of `kind` (clouds, ranges, semantics, labels) keyed by their window's last scan
        stamp, then step: stamp - k * period_ns (period 0 for stamp_mode `input`)."""
        windows: dict[int, dict[int, Output]] = {}
        with self._lock:
            received = {step: list(outputs) for step, outputs in self._received.kind(kind).items()}
        for step in self.steps:
            for output in received.get(step, []):
                windows.setdefault(output.stamp_ns - step * period_ns, {})[step] = output
        return windows

    def wait_window(
        self, last_ns: int, period_ns: int, timeout: float, kind: str = "clouds"
    ) -> dict[int, Output]:
        """Every step of the window ending at `last_ns`; ClientTimeoutError naming the window."""
        if not wait_for(
            lambda: len(self.by_window(period_ns, kind).get(last_ns, {})) == len(self.steps),
            timeout,
        ):
            raise ClientTimeoutError(
                f"the window ending at {last_ns} ns did not arrive in {timeout} s"
            )
        return self.by_window(period_ns, kind)[last_ns]

    def wait_settled(self, timeout: float, quiet: float = 1.0) -> dict[str, str]:
        """Wait until the predictor's counters stop moving for `quiet` s, it holds no work
        (work_pending: every scan it received handled), every window it predicted has arrived
        (needs its /diagnostics) and, subscribed to semantics, every
        prediction was labelled (its label images arrived) or skipped by the labelling stage;
        returns its last diagnostics."""

        def settled() -> bool:
            before = self.diagnostics().get("scans_received")
            time.sleep(quiet)
            diagnostics = self.diagnostics()
            predicted = int(diagnostics.get("windows_predicted", "-1"))
            arrived = len(self.clouds(self.steps[-1]) or self.ranges(self.steps[-1]))
            steady = before is not None and diagnostics.get("scans_received") == before
            steady = steady and diagnostics.get("work_pending", "0") == "0"
            if not self.semantics:
                return steady and predicted == arrived
            labelled = int(diagnostics.get("windows_labelled", "-1"))
            skipped = int(diagnostics.get("windows_labelling_skipped", "0"))
            labels = len(self.labels(self.steps[-1]))
            every_one = labelled + skipped == predicted and labels == labelled
            return steady and predicted == arrived and every_one

        if not wait_for(settled, timeout, 0.0):
            raise ClientTimeoutError(f"the predictor's outputs did not settle in {timeout:.0f} s")
        return self.diagnostics()
