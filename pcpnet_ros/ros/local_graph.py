"""A predictor node and a client node in one process, in a DDS context of their own: what `demo`,
`benchmark` and the tests use to drive the real node over real DDS (through
`pcpnet_ros.ros.client.PredictorClient` on the client node)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter

from pcpnet_ros.ros.predictor_node import PredictorNode

__all__ = ["local_graph", "spun_node"]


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
            # before the nodes go: a spin still in a callback would use them (a loaded CPU
            # took over 2 s once, and the spin after it met a destroyed node)
            spinner.join(10.0)
        if predictor is not None:
            predictor.close()
        if client is not None:
            client.destroy_node()
        rclpy.shutdown(context=context)


@contextmanager
def spun_node(name: str) -> Iterator[Node]:
    """A bare node in a DDS context of its own, spun by an executor thread: the other side of a
    node running in another process. Shut down, with its context, afterwards."""
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node(name, context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield node
    finally:
        executor.shutdown(timeout_sec=1.0)
        spinner.join(10.0)  # before the node goes (see local_graph)
        node.destroy_node()
        rclpy.shutdown(context=context)
