"""A segmentation network scored on a source's true scans: per-class IoU, mean IoU and pixel
accuracy of its labels against the scans' own labels or, for a source without labels, against
another network's labels (agreement, e.g. a simulated-label network against the real RangeNet++
weights on real scans: the sim-to-real gap).

Each scan is projected as lidar-bonnetal projects it (range_image.scan_channels: range, the winning
point's x, y, z and remission); each network takes the channels it was trained on. Targets are
label_image of the scan's labels (0 where empty or unlabeled), or the reference network's
arg-max at the scan's valid pixels; unlabeled target pixels are not scored.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from pcpnet_ros.evaluation.errors import EvaluationError
from pcpnet_ros.evaluation.semantics import open_network
from pcpnet_ros.labels import TRAINING_CLASSES, label_image
from pcpnet_ros.metrics import SegmentationScores, confusion_matrix, segmentation_scores
from pcpnet_ros.range_image import project, scan_channels
from pcpnet_ros.semantics.runtime import SemanticModel
from pcpnet_ros.sources import ScanSource
from pcpnet_ros.visualize import colorize_indexed, colorize_range, save_panels
from pcpnet_ros.window import observed_remission

__all__ = [
    "SegmentationEvaluation",
    "evaluate_segmentation",
    "segmentation_markdown",
    "write_segmentation_report",
]

CLASSES = len(TRAINING_CLASSES)
SOURCE_LABELS = "the source's labels"


@dataclass(frozen=True)
class SegmentationEvaluation:
    """Scores of `model` on `scans` of `source` against `target` (the source's labels or a
    reference model file), with the first scan's images for a picture."""

    model: Path
    source: str
    target: str
    scans: tuple[int, ...]
    target_pixels: tuple[int, ...]
    scores: SegmentationScores
    seconds_per_scan: float
    picture: tuple[npt.NDArray[np.float32], npt.NDArray[np.int64], npt.NDArray[np.int64]]
    colours_rgb: tuple[tuple[int, int, int], ...]

    def to_dict(self) -> dict[str, object]:
        """Plain values for metrics JSON."""
        return {
            "model": str(self.model),
            "source": self.source,
            "target": self.target,
            "scans": list(self.scans),
            "target_pixels": dict(zip(TRAINING_CLASSES, self.target_pixels, strict=True)),
            "miou": self.scores.miou,
            "accuracy": self.scores.accuracy,
            "iou": dict(zip(TRAINING_CLASSES, self.scores.iou, strict=True)),
            "seconds_per_scan": self.seconds_per_scan,
        }


def _classes(model: SemanticModel, channels: npt.NDArray[np.float32]) -> torch.Tensor:
    """The model's arg-max [H, W] on five-channel input [5, H, W] (it takes its own depth)."""
    depth = model.metadata.input_channels
    image = torch.from_numpy(np.ascontiguousarray(channels[None, :depth]))
    return model(image)[0].argmax(dim=0)


def evaluate_segmentation(
    model_path: Path,
    source: ScanSource,
    reference_path: Path | None = None,
    scans: Sequence[int] | None = None,
    progress: Callable[[int], object] = lambda _: None,
) -> SegmentationEvaluation:
    """Score the model file on `scans` of `source` (default all) against the source's labels, or
    against the reference model's labels when given; EvaluationError on scans without labels
    (and no reference) or models that do not fit."""
    network = open_network(model_path, "--model")
    model, geometry = network.model, network.geometry
    reference = None
    if reference_path is not None:
        reference = open_network(reference_path, "--reference", geometry).model
    chosen = tuple(range(len(source)) if scans is None else scans)
    if not chosen:
        raise EvaluationError(f"{source}: no scans to score")
    confusion = np.zeros((CLASSES, CLASSES), dtype=np.int64)
    seconds, picture = 0.0, None
    for index in chosen:
        scan = source[index]
        projection = project(scan.points, geometry)
        remission = None
        if scan.points.shape[1] > 3:
            remission = observed_remission(projection.index, scan.points[:, 3])
        channels = scan_channels(projection, remission)
        if reference is not None:
            targets = _classes(reference, channels).masked_fill(
                torch.from_numpy(~projection.valid), 0
            )
        elif scan.labels is not None:
            targets = torch.from_numpy(label_image(projection.index, scan.labels).astype(np.int64))
        else:
            raise EvaluationError(
                f"{source}: scan {index} has no labels; give --reference MODEL to score "
                "against another network's labels"
            )
        started = time.perf_counter()
        predicted = _classes(model, channels)
        seconds += time.perf_counter() - started
        confusion += confusion_matrix(predicted, targets, CLASSES)
        if picture is None:
            empty = torch.from_numpy(~projection.valid)
            picture = (
                projection.range,
                predicted.masked_fill(empty, -1).numpy(),
                targets.masked_fill(empty, -1).numpy(),
            )
        progress(1)
    assert picture is not None
    return SegmentationEvaluation(
        model_path,
        str(source),
        SOURCE_LABELS if reference_path is None else str(reference_path),
        chosen,
        tuple(int(count) for count in confusion.sum(axis=1)),
        segmentation_scores(confusion),
        seconds / len(chosen),
        picture,
        model.metadata.colours_rgb,
    )


def _percent(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}"


def segmentation_markdown(result: SegmentationEvaluation) -> str:
    """The scores as a markdown table: mean IoU, accuracy, then each class that occurs with
    its share of the target pixels."""
    against = "labels" if result.target == SOURCE_LABELS else "agreement with the reference"
    total = max(sum(result.target_pixels), 1)
    lines = [
        f"{result.model.name} on {result.source}, {len(result.scans)} scans, against "
        f"{result.target} ({sum(result.target_pixels):,} pixels)",
        "",
        f"| class | IoU % ({against}) | target pixels % |",
        "|---|---|---|",
        f"| **mean IoU** | **{_percent(result.scores.miou)}** | |",
        f"| pixel accuracy | {_percent(result.scores.accuracy)} | |",
    ]
    rows = zip(TRAINING_CLASSES, result.scores.iou, result.target_pixels, strict=True)
    for name, value, pixels in rows:
        if value is not None:
            lines.append(f"| {name} | {_percent(value)} | {_percent(pixels / total)} |")
    return "\n".join(lines)


def write_segmentation_report(result: SegmentationEvaluation, out: Path) -> list[Path]:
    """segmentation.json, segmentation.md and segmentation.png (range, labels, targets of the
    first scan) in `out`."""
    out.mkdir(parents=True, exist_ok=True)
    metrics = out / "segmentation.json"
    metrics.write_text(json.dumps(result.to_dict(), indent=2))
    table = out / "segmentation.md"
    table.write_text(segmentation_markdown(result) + "\n")
    colours = np.asarray(result.colours_rgb, dtype=np.uint8)
    ranges, predicted, targets = result.picture
    first = result.scans[0]
    picture = save_panels(
        out / "segmentation.png",
        [
            (f"scan {first}: range", colorize_range(ranges)),
            (f"{result.model.name}: labels", colorize_indexed(predicted, colours)),
            (f"target: {result.target}", colorize_indexed(targets, colours)),
        ],
    )
    return [metrics, table, picture]
