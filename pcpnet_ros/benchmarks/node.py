"""End-to-end latency of the predictor node over real DDS, model time subtracted.

The figure is the node's own: from a scan's arrival in the subscription callback to the
publication of its F-th output, minus the model's forward pass, for real 125k-point scans, with a
subscriber on every cloud topic (and, in a second run, on every range-image topic as well). The
model keeps every pixel (the worst case for the clouds: 131,072 points per step). With a semantic
model, a third run labels all F steps and subscribes to every output (clouds with labels, range,
probability and label images): its figure subtracts both networks' forward passes.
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
    model: Path,
    scans: Sequence[npt.NDArray[np.float32]],
    windows: int,
    range_images: bool,
    semantic_model: Path | None = None,
) -> dict[str, Any]:
    from pcpnet_ros.ros.client import PredictorClient
    from pcpnet_ros.ros.local_graph import local_graph

    parameters = {"model_path": str(model), "semantic_model_path": str(semantic_model or "")}
    semantics = semantic_model is not None
    with local_graph(parameters, "pcpnet_benchmark") as (node, client_node):
        client = PredictorClient(
            client_node, node.future_steps, ranges=range_images, semantics=semantics
        )
        client.wait_connected(10.0)
        past, period = node.window.past_steps, 100_000_000
        kinds: tuple[str, ...] = ("clouds", "ranges") if range_images else ("clouds",)
        kinds += ("semantics", "labels") if semantics else ()
        for number in range(past - 1 + windows):
            client.publish(scans[number % len(scans)], number * period, "velodyne")
            if number >= past - 1:
                for kind in kinds:
                    client.wait_window(number * period, period, 30.0, kind)
        return node.statistics()


def node_timings(
    scans: Sequence[npt.NDArray[np.float32]],
    windows: int = 20,
    semantic_model: Path | None = None,
) -> list[str]:
    """Printable rows: callback-to-F-th-output latency minus model time, two output sets, and
    with `semantic_model` a third with every output, minus both networks."""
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
        if semantic_model is None:
            rows.append("  semantic outputs: not measured (pass --semantic-model FILE)")
            return rows
        result = _run(model, scans, windows, True, semantic_model)
        rows.append(
            f"  {'every output + semantics':<24} end-to-end minus both networks "
            f"{result['overhead_ms']:7.1f} ms   (model {result['inference_ms']:.1f} ms, "
            f"semantic network {result['semantic_inference_ms']:.1f} ms, labelling "
            f"{result['labelling_ms']:.1f} ms in all, projection {result['projection_ms']:.1f} ms,"
            f" dropped {result['windows_dropped']}, median of last 50)"
        )
    return rows
