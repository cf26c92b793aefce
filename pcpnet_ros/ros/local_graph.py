"""A predictor node and a client node in one process, in a DDS context of their own: what `demo`,
`benchmark` and the tests use to drive the real node over real DDS."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import QoSProfile, ReliabilityPolicy

from pcpnet_ros.ros.predictor_node import PredictorNode

__all__ = ["OUTPUT_QOS", "connected", "local_graph", "wait_for"]

OUTPUT_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE)
"""Subscriber profile that matches the predictor's reliable outputs."""


def wait_for(condition: Callable[[], bool], timeout: float, step: float = 0.001) -> bool:
    """Poll `condition` until it holds or `timeout` seconds passed; returns its last value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(step)
    return condition()


def connected(scan_publisher: Publisher, outputs: Sequence[Publisher], timeout: float) -> bool:
    """Wait until every output publisher has a subscriber and the node hears `scan_publisher`."""
    return wait_for(
        lambda: (
            scan_publisher.get_subscription_count() > 0
            and all(p.get_subscription_count() for p in outputs)
        ),
        timeout,
    )


@contextmanager
def local_graph(
    parameters: dict[str, Any] | None = None, client_name: str = "pcpnet_client"
) -> Iterator[tuple[PredictorNode, Node]]:
    """Start a PredictorNode (with parameter overrides) and a client node, spun by one executor
    thread; shut both and their context down afterwards."""
    context = Context()
    rclpy.init(context=context)
    overrides = [Parameter(name, value=value) for name, value in (parameters or {}).items()]
    predictor = client = None
    executor = SingleThreadedExecutor(context=context)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    try:
        predictor = PredictorNode(context=context, parameter_overrides=overrides)
        client = rclpy.create_node(client_name, context=context)
        executor.add_node(predictor)
        executor.add_node(client)
        spinner.start()
        yield predictor, client
    finally:
        executor.shutdown(timeout_sec=1.0)
        if spinner.is_alive():
            spinner.join(2.0)  # before the context goes: a last spin would use it
        if predictor is not None:
            predictor.close()
        if client is not None:
            client.destroy_node()
        rclpy.shutdown(context=context)
