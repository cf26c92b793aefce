"""Semantic scores of a window, the paper's Table III: L_S and semantic similarity per future step
of each method's range images and of the true ones (the upper bound), as the reference computes
them (PCPNet's loss.py, `loss_semantic`; metrics.semantic_loss / semantic_similarity).

The semantic network labels a method's range images as the node labels a prediction (Labeller:
a five-channel network gets x, y, z re-projected from the range and the newest past scan's
remission): the model's range before masking (the reference feeds its raw output), a
baseline's image (-1 where empty); with carried labels (`carried`), the model's range before
masking takes the labels of the newest past scan, labelled once with its own points and
remission, as a node labelling that way publishes them. The true range images go through the
same Labeller as a prediction, so the
upper bound is a perfect range prediction labelled as a prediction is; their L_S is 0 by
definition (the true images are L_S's reference). Target labels for the similarity: the future
scans' own labels (labels.label_image: winners through learning_map, 0 where empty), else the
label model's arg-max on the true scans as lidar-bonnetal projects them (own x, y, z and
remission; 0 where empty), else none (similarity undefined).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

from pcpnet_ros.evaluation.errors import EvaluationError
from pcpnet_ros.evaluation.windows import EvaluationWindow
from pcpnet_ros.metrics import semantic_loss, semantic_similarity
from pcpnet_ros.range_image import SensorGeometry
from pcpnet_ros.semantics.carry import carry_window
from pcpnet_ros.semantics.errors import SemanticModelError
from pcpnet_ros.semantics.labelling import Labeller, Labelling, open_labeller

__all__ = [
    "LABELS_FROM_MODEL",
    "LABELS_FROM_SOURCE",
    "SEMANTIC_METRICS",
    "Semantics",
    "Values",
    "WindowTruth",
    "open_network",
]

SEMANTIC_METRICS = ("semantic_loss", "semantic_similarity")
"""Names of the per-step semantic metrics, in the order tables list them."""

LABELS_FROM_SOURCE = "source"
LABELS_FROM_MODEL = "label_model"
"""Where a window's target labels came from (None: it had none)."""

Values = dict[str, tuple[float | None, ...]]
"""Metric -> its F values, step 1 first (None where undefined)."""


@dataclass(frozen=True)
class WindowTruth:
    """A window's true future range images [F, H, W], the semantic network's probabilities on
    them [F, C, H, W], the target labels [F, H, W] (None: none) and where they came from."""

    range: torch.Tensor
    probabilities: torch.Tensor
    targets: torch.Tensor | None
    labels_from: str | None

    def score(self, probabilities: torch.Tensor) -> Values:
        """L_S and semantic similarity of each step of `probabilities` [F, C, H, W]."""
        steps = range(len(self.range))
        losses = tuple(
            float(
                semantic_loss(
                    probabilities[k : k + 1],
                    self.probabilities[k : k + 1],
                    self.range[k : k + 1],
                )
            )
            for k in steps
        )
        targets = self.targets
        similarity = tuple(
            None
            if targets is None
            else semantic_similarity(probabilities[k : k + 1], targets[k : k + 1])
            for k in steps
        )
        return {"semantic_loss": losses, "semantic_similarity": similarity}


def open_network(path: Path, option: str, geometry: SensorGeometry | None = None) -> Labeller:
    """The segmentation network at `path` (semantics.labelling.open_labeller) on `geometry`
    (None: its own), predicting the SemanticKITTI classes that labels are compared in;
    EvaluationError naming the command-line option and the file otherwise."""
    try:
        return open_labeller(path, geometry, semantic_kitti_classes=True)
    except SemanticModelError as error:
        raise EvaluationError(f"{option} {error}") from None


class Semantics:
    """The semantic network (`semantic_model`) and, optionally, the label model that labels the
    true future scans of windows whose source has no labels; loaded once."""

    def __init__(
        self, semantic_model: Path, label_model: Path | None, geometry: SensorGeometry
    ) -> None:
        self.labeller = open_network(semantic_model, "--semantic-model", geometry)
        self.label_model = (
            None if label_model is None else open_network(label_model, "--label-model", geometry)
        )

    def probabilities(
        self, ranges: npt.NDArray[np.float32], remission: npt.NDArray[np.float32] | None
    ) -> torch.Tensor:
        """The semantic network's class probabilities [F, C, H, W] on range images [F, H, W]."""
        return torch.from_numpy(self.labeller.label(ranges, None, remission).probabilities)

    def carried(self, window: EvaluationWindow, ranges: npt.NDArray[np.float32]) -> Labelling:
        """The window's newest past scan labelled once and its labels carried to range images
        [F, H, W] predicted from it (semantics.carry), as a node with carried labels gives."""
        return carry_window(self.labeller, window.past, ranges)

    def _targets(self, window: EvaluationWindow) -> tuple[torch.Tensor | None, str | None]:
        if window.future_labels is not None:
            return torch.from_numpy(window.future_labels.astype(np.int64)), LABELS_FROM_SOURCE
        if self.label_model is None or window.future_channels is None:
            return None, None
        depth = self.label_model.metadata.input_channels
        channels = np.ascontiguousarray(window.future_channels[:, :depth])
        classes = self.label_model.model(torch.from_numpy(channels)).argmax(dim=1)
        empty = torch.from_numpy(window.future_range <= 0)
        return classes.masked_fill(empty, 0), LABELS_FROM_MODEL

    def truth(self, window: EvaluationWindow) -> WindowTruth:
        """The window's true images through the semantic network, and its target labels."""
        targets, labels_from = self._targets(window)
        probabilities = self.probabilities(window.future_range, window.past.remission)
        return WindowTruth(
            torch.from_numpy(window.future_range), probabilities, targets, labels_from
        )
