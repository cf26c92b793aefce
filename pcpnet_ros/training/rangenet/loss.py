"""train_semantic's loss, as lidar-bonnetal's: cross-entropy (NLL of the clamped softmax)
weighted per class by 1 / (frequency + epsilon_w), the frequencies measured on the training
scans and unlabeled weighted 0."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch
from torch.nn import functional

__all__ = ["class_weights", "segmentation_loss"]


def class_weights(frequencies: npt.NDArray[np.float64], epsilon_w: float) -> torch.Tensor:
    """lidar-bonnetal's loss weights: 1 / (content + epsilon_w), 0 for unlabeled (ignored)."""
    weights = 1.0 / (torch.from_numpy(frequencies).float() + epsilon_w)
    weights[0] = 0.0
    return weights


def segmentation_loss(
    probabilities: torch.Tensor, labels: torch.Tensor, weights: torch.Tensor
) -> torch.Tensor:
    """Weighted NLL of log(softmax clamped at 1e-8) (lidar-bonnetal's xentropy), the weighted
    mean over pixels; 0 (with a gradient) for a batch of unlabeled pixels only."""
    losses = functional.nll_loss(
        torch.log(probabilities.clamp(min=1e-8)), labels, weight=weights, reduction="sum"
    )
    return losses / weights[labels].sum().clamp(min=1e-12)
