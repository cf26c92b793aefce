"""Timings of a RangeNet++: the eager network (reference-style) against its exported file.

The eager runs normalise in Python and run the unfused network, as lidar-bonnetal does; the
exported runs load the written file as a consumer would (oneDNN fusion on). Each is the median of
several runs after warm-up, interleaved so that load from other processes slows all alike.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from pcpnet_ros.semantics.bonnetal import load_bonnetal
from pcpnet_ros.semantics.export import export_semantic_model, normalise, sample_channels
from pcpnet_ros.semantics.runtime import load_semantic_model

__all__ = ["benchmark_semantics"]


def _median_seconds(
    calls: dict[str, Callable[[], Any]], repeats: int, warmups: int
) -> dict[str, float]:
    """Median wall-clock seconds of each call, after `warmups` warm-up runs, round-robin."""
    for call in calls.values():
        for _ in range(warmups):
            call()
    seconds: dict[str, list[float]] = {label: [] for label in calls}
    for _ in range(repeats):
        for label, call in calls.items():
            start = time.perf_counter()
            call()
            seconds[label].append(time.perf_counter() - start)
    return {label: statistics.median(values) for label, values in seconds.items()}


def benchmark_semantics(
    directory: str | Path,
    batch: int = 5,
    repeats: int = 3,
    log: Callable[[str], None] = print,
    warmups: int = 2,
) -> dict[str, float]:
    """Print and return seconds of the eager and the exported network at batch 1 and at batch
    `batch` for the lidar-bonnetal model in `directory`, each after `warmups` untimed runs."""
    network, model = load_bonnetal(directory)
    inputs = sample_channels(model, batch)
    with tempfile.TemporaryDirectory() as scratch:
        path = Path(scratch) / "rangenet.pt"
        export_semantic_model(network, model, path, log=lambda _: None)
        exported = load_semantic_model(path)
    with torch.inference_mode():
        timings = _median_seconds(
            {
                "eager, batch 1": lambda: network(normalise(inputs[:1], model)),
                "exported, batch 1": lambda: exported(inputs[:1]),
                f"eager, batch {batch}": lambda: network(normalise(inputs, model)),
                f"exported, batch {batch}": lambda: exported(inputs),
            },
            repeats,
            warmups,
        )
    h, w = model.geometry["height"], model.geometry["width"]
    log(
        f"RangeNet++ {model.config.backbone}, {len(model.channels)} input channel(s), {h} x {w}, "
        f"{torch.get_num_threads()} threads, fp32 (median of {repeats} after {warmups} warm-up "
        "runs)"
    )
    for label, seconds in timings.items():
        log(f"  {label:<20} {seconds:8.3f} s")
    for size in sorted({1, batch}):
        ratio = timings[f"eager, batch {size}"] / timings[f"exported, batch {size}"]
        log(f"  speed-up at batch {size}: {ratio:.1f}x")
    return timings
