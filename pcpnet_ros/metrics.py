"""PCPNet's metrics and losses: Chamfer distance, L_R, L_M, L_S and semantic similarity.

Each follows the reference implementation's arithmetic (where the paper's wording is looser, the
reference wins: its numbers are what users compare against). The losses take tensors, so training
back-propagates through them; numpy arrays are accepted and converted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch
from scipy.spatial import cKDTree
from torch.nn import functional

from pcpnet_ros.errors import PcpnetError

__all__ = [
    "PAPER_SAMPLED_POINTS",
    "ChamferResult",
    "MetricError",
    "chamfer",
    "chamfer_distance",
    "mask_loss",
    "range_loss",
    "semantic_loss",
    "semantic_similarity",
]

PAPER_SAMPLED_POINTS = 65536
"""Points per cloud in the paper's second table (Chamfer distance on random subsets)."""

EMPTY = -1.0


class MetricError(PcpnetError, ValueError):
    """Inputs a metric cannot be computed on (wrong shapes, empty clouds, too few points)."""


@dataclass(frozen=True)
class ChamferResult:
    """Chamfer distance (m^2) and its two directed halves."""

    distance: float
    predicted_to_target: float
    target_to_predicted: float


def _cloud(points: npt.ArrayLike, name: str) -> npt.NDArray[np.float64]:
    array = np.asarray(points, dtype=np.float64)
    if array.ndim != 2 or array.shape[1] != 3:
        raise MetricError(f"{name} must be an (N, 3) array, got shape {array.shape}")
    if not len(array):
        raise MetricError(f"{name} is empty: the Chamfer distance needs points on both sides")
    return array


def _sample(
    points: npt.NDArray[np.float64], count: int, rng: np.random.Generator, name: str
) -> npt.NDArray[np.float64]:
    if len(points) < count:
        raise MetricError(f"{name} has {len(points)} points, fewer than the {count} to sample")
    return points[rng.choice(len(points), size=count, replace=False)]


def _mean_squared_nearest(
    queries: npt.NDArray[np.float64], reference: npt.NDArray[np.float64]
) -> float:
    distances, _ = cKDTree(reference).query(queries, k=1, workers=-1)
    return float(np.mean(np.square(distances)))


def chamfer(
    predicted: npt.ArrayLike,
    target: npt.ArrayLike,
    samples: int | None = None,
    seed: int = 0,
) -> ChamferResult:
    """Chamfer distance of two clouds (N, 3) and (M, 3): mean squared distance from each predicted
    point to its nearest target point plus the same from target to predicted, exact (KD-trees).

    With `samples`, both clouds are first reduced to that many random points (seeded), as in the
    paper's comparison on 65,536 points.
    """
    predicted_points = _cloud(predicted, "predicted")
    target_points = _cloud(target, "target")
    if samples is not None:
        rng = np.random.default_rng(seed)
        predicted_points = _sample(predicted_points, samples, rng, "predicted")
        target_points = _sample(target_points, samples, rng, "target")
    forward = _mean_squared_nearest(predicted_points, target_points)
    backward = _mean_squared_nearest(target_points, predicted_points)
    return ChamferResult(forward + backward, forward, backward)


def chamfer_distance(
    predicted: npt.ArrayLike,
    target: npt.ArrayLike,
    samples: int | None = None,
    seed: int = 0,
) -> float:
    """The Chamfer distance (m^2) of `chamfer` as a plain float."""
    return chamfer(predicted, target, samples, seed).distance


def _tensor(values: torch.Tensor | npt.ArrayLike) -> torch.Tensor:
    return values if isinstance(values, torch.Tensor) else torch.as_tensor(np.asarray(values))


def _same_shape(first: torch.Tensor, second: torch.Tensor, what: str) -> None:
    if first.shape != second.shape:
        raise MetricError(f"{what}: shapes differ, {tuple(first.shape)} vs {tuple(second.shape)}")


def range_loss(
    predicted_range: torch.Tensor | npt.ArrayLike, target_range: torch.Tensor | npt.ArrayLike
) -> torch.Tensor:
    """L_R: L1 between predicted and true ranges, counted only where the target has a point.

    As in the reference, the predicted range is set to -1 where the target is empty and the mean
    runs over all pixels, so empty target pixels contribute zero but still count in the mean.
    """
    predicted, target = _tensor(predicted_range), _tensor(target_range)
    _same_shape(predicted, target, "range_loss")
    masked = torch.where(target == EMPTY, torch.full_like(predicted, EMPTY), predicted)
    return functional.l1_loss(masked, target.to(masked.dtype))


def mask_loss(
    mask_logits: torch.Tensor | npt.ArrayLike, target_range: torch.Tensor | npt.ArrayLike
) -> torch.Tensor:
    """L_M: mean binary cross-entropy of the predicted mask logits against target validity."""
    logits, target = _tensor(mask_logits), _tensor(target_range)
    _same_shape(logits, target, "mask_loss")
    return functional.binary_cross_entropy_with_logits(logits, (target > 0).to(logits.dtype))


def semantic_loss(
    predicted_probabilities: torch.Tensor | npt.ArrayLike,
    target_probabilities: torch.Tensor | npt.ArrayLike,
    target_range: torch.Tensor | npt.ArrayLike,
) -> torch.Tensor:
    """L_S: L1 between the semantic network's class probabilities [B, C, H, W] on the predicted
    and on the true range image, zeroed where the true image [B, H, W] is empty, mean of all."""
    predicted, target = _tensor(predicted_probabilities), _tensor(target_probabilities)
    ranges = _tensor(target_range)
    _same_shape(predicted, target, "semantic_loss")
    if ranges.shape != predicted.shape[:1] + predicted.shape[2:]:
        raise MetricError(
            f"semantic_loss: target range {tuple(ranges.shape)} does not match probabilities "
            f"{tuple(predicted.shape)} without the class axis"
        )
    empty = (ranges == EMPTY).unsqueeze(1).expand_as(predicted)
    fill = torch.full_like(predicted, EMPTY)
    return functional.l1_loss(torch.where(empty, fill, predicted), torch.where(empty, fill, target))


def semantic_similarity(
    probabilities: torch.Tensor | npt.ArrayLike,
    labels: torch.Tensor | npt.ArrayLike,
    ignore_index: int = -100,
) -> float:
    """C / mean over pixels of -log p(label): class probabilities [B, C, H, W] against training
    labels [B, H, W] (0..C-1); higher is better, C = number of classes, as in the reference."""
    probs, targets = _tensor(probabilities), _tensor(labels).long()
    if probs.dim() != 4 or targets.shape != probs.shape[:1] + probs.shape[2:]:
        raise MetricError(
            f"semantic_similarity: need probabilities [B, C, H, W] and labels [B, H, W], got "
            f"{tuple(probs.shape)} and {tuple(targets.shape)}"
        )
    negative_log = functional.nll_loss(
        torch.log(probs.clamp(min=1e-8)), targets, ignore_index=ignore_index
    )
    return float(probs.shape[1] / negative_log)
