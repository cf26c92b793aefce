"""The training loss L = L_R + L_M + alpha_S L_S + alpha_C L_C + alpha_V L_V + alpha_W L_W,
differentiable.

L_V (not in the paper) is the mean L1 range error on the pixels where the true future scan sees
a moving class (labels: simulated drives, SemanticKITTI): movers are a few percent of the
pixels, so L_R barely sees them and the rigid-world prior, which freezes them, is already
nearly optimal for it.

L_W (not in the paper) is the range and mask error on the pixels where the rigid-world prior
is wrong (`prior_wrong`): a frozen mover where the truth sees what was behind it, a mover's new
place, a disocclusion. It needs no labels, and unlike L_V it sees the frozen copy of a mover,
which costs L_V nothing.

L_R and L_M are metrics.range_loss and mask_loss on the whole batch. L_C is the squared Chamfer
distance (both directions, as metrics.chamfer) between the re-projected predicted points (mask >=
threshold) and the true ones, each cloud first reduced to `points` random pixels (with
replacement, seeded per window): nearest neighbours are found without gradient, the distances to
them are differentiated, so the loss is exact for the sampled clouds and cheap in memory.

L_S is the authors' (pcpnet/models/loss.py, loss_semantic): a frozen RangeNet++ (eval mode)
classifies a random future step of the predicted range image (the raw prediction, no mask) and
of the true one; L_S = metrics.semantic_loss, the mean L1 between the two softmaxes with both
set to -1 where the true image is empty. The gradient flows through the network into the
prediction only. The network is an exported TorchScript file (frozen: constant weights, batch
norm folded) reading the range, or the range and x, y, z (`train_semantic --channels geometry`:
each pixel's point along its centre's direction, as a labelled prediction's), called outside
inference mode so it is differentiable in its input. The step is drawn per window from its seed
(the authors draw one per batch), so the loss does not depend on how windows are split into
batches or processes.
"""

from __future__ import annotations

import hashlib
import math
import random
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch.nn import functional

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.metrics import mask_loss, range_loss, semantic_loss
from pcpnet_ros.model_file import load_module
from pcpnet_ros.range_image import SensorGeometry, reprojection_factors
from pcpnet_ros.semantics.errors import SemanticModelError
from pcpnet_ros.semantics.runtime import read_semantic_metadata
from pcpnet_ros.training.errors import TrainingError

__all__ = [
    "PRIOR_ERROR",
    "LossTerms",
    "SemanticTerm",
    "chamfer_loss",
    "load_semantic_term",
    "mover_loss",
    "prior_error_loss",
    "prior_wrong",
    "semantic_term_loss",
    "training_loss",
]


PRIOR_ERROR = 1.0
"""Metres: a prior pixel this far from the true range is wrong for L_W (beam resampling and
surface noise of a rigid world stay well below it; a mover's frozen copy and a disocclusion
are metres off)."""


@dataclass(frozen=True)
class LossTerms:
    """The total loss and its terms (chamfer is None when alpha_C = 0, semantic without a
    semantic network, movers without a mover-weighted loss, prior_error without L_W: not
    computed)."""

    total: torch.Tensor
    range: torch.Tensor
    mask: torch.Tensor
    chamfer: torch.Tensor | None
    semantic: torch.Tensor | None = None
    movers: torch.Tensor | None = None
    prior_error: torch.Tensor | None = None


@dataclass(frozen=True)
class SemanticTerm:
    """alpha_S and the frozen segmentation network of L_S (raw channels [B, C, H, W] -> softmax
    [B, classes, H, W]); `directions` [3, H, W], each pixel centre's unit vector, for a network
    that reads x, y, z (C = 5, its remission unread), None for a range-only one (C = 1); sha256
    identifies its file for resumption."""

    weight: float
    network: torch.jit.ScriptModule
    sha256: str
    directions: torch.Tensor | None = None

    def inputs(self, ranges: torch.Tensor) -> torch.Tensor:
        """The network's raw input for range images [B, H, W] (differentiable)."""
        if self.directions is None:
            return ranges[:, None]
        points = ranges[:, None] * self.directions[None]
        return torch.cat([ranges[:, None], points, torch.zeros_like(ranges[:, None])], dim=1)


def load_semantic_term(
    path: Path, weight: float, geometry: SensorGeometry, device: torch.device
) -> SemanticTerm:
    """The exported RangeNet++ `path` as L_S's network; TrainingError unless it reads no
    remission (which predictions lack) and is made for `geometry`."""
    try:
        metadata = read_semantic_metadata(path)
        network = load_module(path, device, SemanticModelError)
    except PcpnetError as error:
        raise TrainingError(f"--semantic-model: {error}") from None
    if "remission" in metadata.channels:
        raise TrainingError(
            f"--semantic-model {path}: a {metadata.input_channels}-channel network needs "
            "remission, which the training cache (ranges only) does not hold; give one without "
            "(train_semantic --channels range or geometry)"
        )
    theirs = metadata.geometry
    mine = (geometry.height, geometry.width, geometry.fov_up_deg, geometry.fov_down_deg)
    fits = all(
        math.isclose(float(theirs[name]), value, abs_tol=1e-6)
        for name, value in zip(("height", "width", "fov_up_deg", "fov_down_deg"), mine, strict=True)
    )
    if not fits:
        raise TrainingError(
            f"--semantic-model {path}: made for {theirs['height']} x {theirs['width']} "
            f"(fov {theirs['fov_up_deg']} / {theirs['fov_down_deg']} deg), the network predicts "
            f"{geometry.height} x {geometry.width} (fov {geometry.fov_up_deg} / "
            f"{geometry.fov_down_deg} deg)"
        )
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    directions = None
    if metadata.input_channels > 1:
        factors = reprojection_factors(geometry).transpose(2, 0, 1)
        directions = torch.from_numpy(factors.copy()).to(device)
    return SemanticTerm(weight, network.eval(), digest, directions)


def semantic_term_loss(
    predicted_range: torch.Tensor,
    target_range: torch.Tensor,
    term: SemanticTerm,
    seeds: Sequence[int],
) -> torch.Tensor:
    """L_S on outputs and targets [B, F, H, W]: each window's step drawn from its seed."""
    steps = [random.Random(seed).randrange(predicted_range.shape[1]) for seed in seeds]
    windows = torch.arange(len(steps), device=predicted_range.device)
    chosen = torch.tensor(steps, device=predicted_range.device)
    predicted, target = predicted_range[windows, chosen], target_range[windows, chosen]
    with torch.no_grad():
        truth = term.network(term.inputs(target))
    return semantic_loss(term.network(term.inputs(predicted)), truth, target)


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


def mover_loss(
    predicted_range: torch.Tensor, target_range: torch.Tensor, movers: torch.Tensor
) -> torch.Tensor:
    """L_V: mean |predicted - true range| over the mover pixels [B, F, H, W] (bool; 0 when
    there is none)."""
    errors = (predicted_range - target_range).abs()[movers]
    return errors.mean() if errors.numel() else predicted_range.sum() * 0.0


def prior_wrong(prior: torch.Tensor, target_range: torch.Tensor) -> torch.Tensor:
    """The pixels [B, F, H, W] (bool) where the prior (EMPTY where empty) is wrong: more than
    PRIOR_ERROR from the true range, or exactly one of the two empty."""
    seen, predicted = target_range > 0, prior > 0
    far = (prior - target_range).abs() > PRIOR_ERROR
    return (seen != predicted) | (seen & predicted & far)


def prior_error_loss(
    predicted_range: torch.Tensor,
    mask_logits: torch.Tensor,
    target_range: torch.Tensor,
    prior: torch.Tensor,
) -> torch.Tensor:
    """L_W: on the pixels where the prior is wrong (`prior_wrong`), the mean |predicted - true
    range| where the truth has a point plus the mean binary cross-entropy of the mask against
    the truth's validity (0 where the prior is right everywhere)."""
    wrong = prior_wrong(prior, target_range)
    if not wrong.any():
        return predicted_range.sum() * 0.0
    seen = target_range > 0
    loss = functional.binary_cross_entropy_with_logits(
        mask_logits[wrong], seen[wrong].to(mask_logits.dtype)
    )
    return loss + mover_loss(predicted_range, target_range, wrong & seen)  # L1 on those pixels


def training_loss(
    predicted_range: torch.Tensor,
    mask_logits: torch.Tensor,
    target_range: torch.Tensor,
    chamfer_weight: float,
    geometry: SensorGeometry,
    mask_threshold: float,
    points: int,
    seeds: Sequence[int],
    semantic: SemanticTerm | None = None,
    movers: torch.Tensor | None = None,
    mover_weight: float = 0.0,
    prior: torch.Tensor | None = None,
    prior_error_weight: float = 0.0,
) -> LossTerms:
    """L_R + L_M + alpha_S L_S + chamfer_weight * L_C + mover_weight * L_V +
    prior_error_weight * L_W on outputs and targets [B, F, H, W] (fp32); L_S only with a
    `semantic` term, L_V only with `movers` [B, F, H, W], L_W only with the `prior`
    [B, F, H, W]."""
    ranges, logits = predicted_range.float(), mask_logits.float()
    l_r, l_m = range_loss(ranges, target_range), mask_loss(logits, target_range)
    total, l_s, l_c = l_r + l_m, None, None
    if semantic is not None:
        l_s = semantic_term_loss(ranges, target_range, semantic, seeds)
        total = total + semantic.weight * l_s
    if chamfer_weight != 0:
        l_c = chamfer_loss(ranges, logits, target_range, geometry, mask_threshold, points, seeds)
        total = total + chamfer_weight * l_c
    l_v = None
    if movers is not None:
        l_v = mover_loss(ranges, target_range, movers)
        total = total + mover_weight * l_v
    l_w = None
    if prior is not None:
        l_w = prior_error_loss(ranges, logits, target_range, prior)
        total = total + prior_error_weight * l_w
    return LossTerms(total, l_r, l_m, l_c, l_s, l_v, l_w)
