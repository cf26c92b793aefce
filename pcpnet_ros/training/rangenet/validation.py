"""train_semantic's validation: a RangeNet++ scored on scans evenly spaced over the validation
sources (metrics.segmentation_scores: mean IoU over the classes that occur, pixel accuracy),
and the CSV cells its scores fill."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from pcpnet_ros.labels import TRAINING_CLASSES
from pcpnet_ros.metrics import SegmentationScores, confusion_matrix, segmentation_scores
from pcpnet_ros.training.log import loss_figure, save_figure, series
from pcpnet_ros.training.rangenet.config import CLASSES
from pcpnet_ros.training.rangenet.data import ScanSet

__all__ = ["SCORE_COLUMNS", "SemanticValidation", "plot_semantic_curves", "score_cells"]

SCORE_COLUMNS = (
    "val_miou",
    "val_accuracy",
    *(f"val_iou_{name}" for name in TRAINING_CLASSES[1:]),
)
"""semantic.csv's validation columns."""


class SemanticValidation:
    """`count` scans evenly spaced over the validation sources, scored on demand."""

    def __init__(self, scans: ScanSet, count: int, batch: int) -> None:
        picks = np.linspace(0, len(scans) - 1, min(count, len(scans))).round().astype(int)
        self.scans, self.indices, self.batch = scans, sorted(set(picks.tolist())), batch

    def __call__(self, network: nn.Module, device: torch.device) -> SegmentationScores:
        """The network's scores (eval mode, left in train mode)."""
        network.eval()
        confusion = np.zeros((CLASSES, CLASSES), dtype=np.int64)
        for first in range(0, len(self.indices), self.batch):
            chosen = self.indices[first : first + self.batch]
            channels = torch.from_numpy(np.stack([self.scans[i][0] for i in chosen]))
            labels = torch.from_numpy(np.stack([self.scans[i][1] for i in chosen])).long()
            with torch.inference_mode():
                predicted = network(channels.to(device)).argmax(dim=1).cpu()
            confusion += confusion_matrix(predicted, labels, CLASSES)
        network.train()
        return segmentation_scores(confusion)


def score_cells(scores: SegmentationScores) -> dict[str, float | None]:
    """The SCORE_COLUMNS of one validation."""
    per_class = zip(TRAINING_CLASSES[1:], scores.iou[1:], strict=True)
    return {
        "val_miou": scores.miou,
        "val_accuracy": scores.accuracy,
        **{f"val_iou_{name}": value for name, value in per_class},
    }


def plot_semantic_curves(log: Path, out: Path) -> None:
    """Training loss and validation mean IoU of the CSV `log` against samples seen, as PNG."""
    rows, figure, right = loss_figure(log, "weighted cross-entropy")
    right.plot(*series(rows, "val_miou"), marker="o", label="RangeNet++")
    right.set(xlabel="samples seen", ylabel="mean IoU", title="validation")
    right.legend()
    save_figure(figure, out)
