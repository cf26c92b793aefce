"""The training loss L = L_R + L_M + alpha_C L_C, differentiable.

L_R and L_M are metrics.range_loss and mask_loss on the whole batch. L_C is the squared Chamfer
distance (both directions, as metrics.chamfer) between the re-projected predicted points (mask >=
threshold) and the true ones, each cloud first reduced to `points` random pixels (with
replacement, seeded per window): nearest neighbours are found without gradient, the distances to
them are differentiated, so the loss is exact for the sampled clouds and cheap in memory.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from pcpnet_ros.metrics import mask_loss, range_loss
from pcpnet_ros.range_image import SensorGeometry, reprojection_factors

__all__ = ["LossTerms", "chamfer_loss", "training_loss"]


@dataclass(frozen=True)
class LossTerms:
    """The total loss and its terms (chamfer is None when alpha_C = 0: not computed)."""

    total: torch.Tensor
    range: torch.Tensor
    mask: torch.Tensor
    chamfer: torch.Tensor | None


def _sampled(
    values: torch.Tensor, keep: torch.Tensor, points: int, generator: torch.Generator
) -> torch.Tensor:
    """Indices of `points` random pixels where `keep` holds (with replacement)."""
    (kept,) = torch.nonzero(keep, as_tuple=True)
    chosen = torch.randint(len(kept), (points,), generator=generator, device=values.device)
    return kept[chosen]


def _chamfer(predicted: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Squared Chamfer distance of two clouds [N, 3], [M, 3] (gradient through both)."""
    with torch.no_grad():
        distances = torch.cdist(predicted, target)
        to_target, to_predicted = distances.argmin(dim=1), distances.argmin(dim=0)
    forward = (predicted - target[to_target]).square().sum(dim=1).mean()
    backward = (target - predicted[to_predicted]).square().sum(dim=1).mean()
    return forward + backward


def chamfer_loss(
    predicted_range: torch.Tensor,
    mask_logits: torch.Tensor,
    target_range: torch.Tensor,
    geometry: SensorGeometry,
    mask_threshold: float,
    points: int,
    seeds: Sequence[int],
) -> torch.Tensor:
    """L_C: mean over windows and steps [B, F] of the sampled squared Chamfer distance (m^2);
    pairs with an empty predicted or true cloud are left out (0 when all are)."""
    device = predicted_range.device
    factors = torch.from_numpy(reprojection_factors(geometry).reshape(-1, 3).copy()).to(device)
    threshold = math.log(mask_threshold / (1.0 - mask_threshold))
    terms = []
    for window, seed in enumerate(seeds):
        generator = torch.Generator(device=device).manual_seed(seed)
        for step in range(predicted_range.shape[1]):
            ranges = predicted_range[window, step].reshape(-1)
            keep = mask_logits[window, step].reshape(-1).detach() >= threshold
            truth = target_range[window, step].reshape(-1)
            if not keep.any() or not (truth > 0).any():
                continue
            mine = _sampled(ranges, keep, points, generator)
            theirs = _sampled(truth, truth > 0, points, generator)
            cloud = ranges[mine, None].float() * factors[mine]
            terms.append(_chamfer(cloud, truth[theirs, None] * factors[theirs]))
    return torch.stack(terms).mean() if terms else predicted_range.sum() * 0.0


def training_loss(
    predicted_range: torch.Tensor,
    mask_logits: torch.Tensor,
    target_range: torch.Tensor,
    chamfer_weight: float,
    geometry: SensorGeometry,
    mask_threshold: float,
    points: int,
    seeds: Sequence[int],
) -> LossTerms:
    """L_R + L_M + chamfer_weight * L_C on outputs and targets [B, F, H, W] (fp32)."""
    ranges, logits = predicted_range.float(), mask_logits.float()
    l_r, l_m = range_loss(ranges, target_range), mask_loss(logits, target_range)
    if chamfer_weight == 0:
        return LossTerms(l_r + l_m, l_r, l_m, None)
    l_c = chamfer_loss(ranges, logits, target_range, geometry, mask_threshold, points, seeds)
    return LossTerms(l_r + l_m + chamfer_weight * l_c, l_r, l_m, l_c)
