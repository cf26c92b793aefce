"""PCPNet's metrics and losses: Chamfer distance, L_R, L_M, L_S and semantic similarity, and a
segmentation network's IoU.

Each follows the reference implementation's arithmetic (where the paper's wording is looser, the
reference wins: its numbers are what users compare against). The losses take tensors, so training
back-propagates through them; numpy arrays are accepted and converted.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch
from scipy.spatial import cKDTree
from torch.nn import functional

from pcpnet_ros.errors import PcpnetError
from pcpnet_ros.range_image import EMPTY, KITTI_HDL64, SensorGeometry, reproject

__all__ = [
    "PAPER_SAMPLED_POINTS",
    "SHELL_RANGES",
    "ChamferResult",
    "MetricError",
    "SegmentationScores",
    "chamfer",
    "chamfer_distance",
    "chamfer_timings",
    "confusion_matrix",
    "mask_loss",
    "range_loss",
    "segmentation_scores",
    "semantic_loss",
    "semantic_similarity",
]

PAPER_SAMPLED_POINTS = 65536
"""Points per cloud in the paper's second table (Chamfer distance on random subsets)."""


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
    if not np.isfinite(array).all():
        raise MetricError(f"{name} holds non-finite coordinates")
    return array


def _sample(
    points: npt.NDArray[np.float64], count: int, rng: np.random.Generator, name: str
) -> npt.NDArray[np.float64]:
    if len(points) < count:
        raise MetricError(f"{name} has {len(points)} points, fewer than the {count} to sample")
    return points[rng.choice(len(points), size=count, replace=False)]


_NEAR = 1.0
"""Nearest distances (m) up to this come from one plain KD-tree query; farther queries go through
the lifted search, since KD-tree boxes stop pruning where a cloud surrounds the query."""

_BAND = 2.0
"""Range (m) bounding the first reference band; band k >= 1 holds [2^(k-1), 2^k) * _BAND."""

_QUERY_SCALES = (2.0, 8.0, 32.0)
"""Query ranges (m) the lifted trees are made for: a query of range r uses the largest scale <= r
(one below the first goes to the plain KD-tree)."""

_NEIGHBOURS = (8, 64)
"""Candidates per query and band, tried in turn; a query they do not settle falls back to the
plain KD-tree."""

_MARGIN = 1e-9
"""Relative slack on the lower bounds, far above float64 rounding."""


def _tree(points: npt.NDArray[np.float64]) -> cKDTree:
    """KD-tree with sliding-midpoint splits and uncompacted boxes: on LiDAR clouds queried from afar
    it visits 3-7 times fewer nodes than scipy's balanced, compacted default."""
    return cKDTree(points, balanced_tree=False, compact_nodes=False)


def _lift(
    directions: npt.NDArray[np.float64], ranges: npt.NDArray[np.float64], factor: float
) -> npt.NDArray[np.float64]:
    """Points in the lifted space (factor * unit direction, range)."""
    return np.concatenate([directions * factor, ranges[:, None]], axis=1)


@dataclass(frozen=True)
class _Band:
    """Reference points whose range lies in [low, high], with KD-trees of their lifted points.

    For a query q of range r >= scale and a point p of this band, with unit directions u,
    |q - p|^2 = (r - |p|)^2 + r |p| |u_q - u_p|^2 >= (r - |p|)^2 + scale * low * |u_q - u_p|^2,
    the squared distance of the lifted points (sqrt(scale * low) u, range). So the k-th lifted
    neighbour bounds every point the k nearest miss. Lifted, a query inside a hollow shell sits
    on the shell's surface (its direction does), where KD-tree boxes prune again.
    """

    points: npt.NDArray[np.float64]
    low: float
    high: float
    trees: tuple[cKDTree, ...]

    def gap(self, ranges: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Distance from each range to [low, high]: no point of the band is closer to a query."""
        return np.maximum(0.0, np.maximum(self.low - ranges, ranges - self.high))

    def search(
        self,
        queries: npt.NDArray[np.float64],
        ranges: npt.NDArray[np.float64],
        scale: int,
        neighbours: int,
    ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(squared distance to the nearest of the candidates, squared lower bound for every
        other point of the band) for queries of scale number `scale`."""
        count = min(neighbours, len(self.points))
        factor = float(np.sqrt(_QUERY_SCALES[scale] * self.low))
        lifted = _lift(queries / ranges[:, None], ranges, factor)
        bounds, index = self.trees[scale].query(lifted, k=count, workers=-1)
        bounds, index = bounds.reshape(len(queries), count), index.reshape(len(queries), count)
        squared = np.square(self.points[index] - queries[:, None, :]).sum(axis=-1).min(axis=1)
        if count == len(self.points):
            return squared, np.full(len(queries), np.inf)
        return squared, np.square(bounds[:, -1])


def _bands(reference: npt.NDArray[np.float64]) -> list[_Band]:
    ranges = np.linalg.norm(reference, axis=1)
    octave = np.floor(np.log2(np.maximum(ranges, _BAND) / _BAND)) + (ranges >= _BAND)
    bands = []
    for value in np.unique(octave):
        members = octave == value
        points, band_ranges = reference[members], ranges[members]
        directions = points / np.maximum(band_ranges, np.finfo(np.float64).tiny)[:, None]
        low = float(band_ranges.min())
        trees = tuple(
            _tree(_lift(directions, band_ranges, float(np.sqrt(scale * low))))
            for scale in _QUERY_SCALES
        )
        bands.append(_Band(points, low, float(band_ranges.max()), trees))
    return bands


def _far_squared_nearest(
    queries: npt.NDArray[np.float64], reference: npt.NDArray[np.float64], tree: cKDTree
) -> npt.NDArray[np.float64]:
    """Exact squared nearest distances for queries with none within _NEAR: a query radially apart
    from its nearest range band (inside or outside a shell) takes candidates from that band first,
    then from every band that could still hold a nearer point, and is settled once every band's
    lower bound reaches its best; any other query goes to the plain KD-tree."""
    ranges = np.linalg.norm(queries, axis=1)
    scales = np.searchsorted(np.asarray(_QUERY_SCALES), ranges, side="right") - 1
    bands = _bands(reference)
    gaps = np.square(np.stack([band.gap(ranges) for band in bands]))
    own = np.argmin(gaps, axis=0)
    best = np.full(len(queries), np.inf)
    # a query within its own band's ranges is not enclosed by it: the plain KD-tree prunes there
    plain = (scales < 0) | (gaps[own, np.arange(len(queries))] == 0)
    pending = ~plain
    for neighbours in _NEIGHBOURS:
        bounds = np.full((len(bands), len(queries)), np.inf)  # not searched: excluded by the gap
        for first in (True, False):
            for number, band in enumerate(bands):
                chosen = own == number if first else (own != number) & (gaps[number] < best)
                for scale in range(len(_QUERY_SCALES)):
                    (rows,) = np.nonzero(pending & chosen & (scales == scale))
                    if len(rows):
                        found, bound = band.search(queries[rows], ranges[rows], scale, neighbours)
                        best[rows] = np.minimum(best[rows], found)
                        bounds[number, rows] = bound
        settled = np.all((bounds >= best * (1.0 + _MARGIN)) | (gaps >= best), axis=0)
        pending &= ~settled
        if not pending.any():
            break
    (rows,) = np.nonzero(pending | plain)
    best[rows] = np.square(tree.query(queries[rows], k=1, workers=-1)[0])
    return best


def _squared_nearest(
    queries: npt.NDArray[np.float64], reference: npt.NDArray[np.float64]
) -> npt.NDArray[np.float64]:
    """Exact squared distance from each query to its nearest reference point."""
    tree = _tree(reference)
    distances, _ = tree.query(queries, k=1, distance_upper_bound=_NEAR, workers=-1)
    squared: npt.NDArray[np.float64] = np.square(distances)
    (far,) = np.nonzero(~np.isfinite(distances))
    if len(far):
        squared[far] = _far_squared_nearest(queries[far], reference, tree)
    return squared


def _mean_squared_nearest(
    queries: npt.NDArray[np.float64], reference: npt.NDArray[np.float64]
) -> float:
    return float(np.mean(_squared_nearest(queries, reference)))


def chamfer(
    predicted: npt.ArrayLike,
    target: npt.ArrayLike,
    samples: int | None = None,
    seed: int = 0,
) -> ChamferResult:
    """Chamfer distance of two clouds (N, 3) and (M, 3): mean squared distance from each predicted
    point to its nearest target point plus the same from target to predicted, exact (KD-trees,
    with a sensor-centred search for far queries, so a hollow shell around the target stays fast).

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


SHELL_RANGES = (5.0, 20.0, 50.0)
"""Constant ranges (m) of the hollow-shell predictions that `chamfer_timings` scores."""


def chamfer_timings(
    first: npt.ArrayLike, second: npt.ArrayLike, geometry: SensorGeometry = KITTI_HDL64
) -> list[str]:
    """Table rows timing `chamfer` on two real clouds (N, 3) and on hollow shells (every pixel at
    one range, or nearly: an untrained model's output) against `second`: the worst case for
    KD-trees."""
    target = _cloud(second, "second")
    cases = [("scan vs scan", _cloud(first, "first"))]
    for shell_range in SHELL_RANGES:
        shell = reproject(np.full(geometry.shape, shell_range, dtype=np.float32), geometry)
        cases.append((f"{shell_range:g} m shell vs scan", shell.astype(np.float64)))
    rough = 20.0 + np.random.default_rng(0).uniform(-0.05, 0.05, geometry.shape)
    shell = reproject(rough.astype(np.float32), geometry)
    cases.append(("20 +- 0.05 m shell vs scan", shell.astype(np.float64)))
    rows = []
    for name, predicted in cases:
        start = time.perf_counter()
        result = chamfer(predicted, target)
        elapsed = time.perf_counter() - start
        rows.append(
            f"chamfer {name:<20} {len(predicted):>7} x {len(target):<7} points "
            f"{elapsed:7.3f} s  {result.distance:10.4f} m^2"
        )
    return rows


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


@dataclass(frozen=True)
class SegmentationScores:
    """Mean IoU, pixel accuracy (labelled pixels) and each class's IoU (None where the class is
    neither in the labels nor predicted, and for class 0, unlabeled)."""

    miou: float | None
    accuracy: float | None
    iou: tuple[float | None, ...]


def confusion_matrix(
    predicted: torch.Tensor, labels: torch.Tensor, classes: int
) -> npt.NDArray[np.int64]:
    """[classes, classes] counts of (true, predicted) class pairs over the labelled pixels
    (labels > 0: class 0 is unlabeled, as lidar-bonnetal ignores it)."""
    kept = labels > 0
    pairs = labels[kept].long() * classes + predicted[kept].long()
    counts = torch.bincount(pairs, minlength=classes * classes)
    matrix: npt.NDArray[np.int64] = counts.view(classes, classes).numpy().astype(np.int64)
    return matrix


def segmentation_scores(confusion: npt.NDArray[np.int64]) -> SegmentationScores:
    """IoU tp / (tp + fp + fn) per class, their mean over the classes 1.. that occur in the
    labels or predictions (lidar-bonnetal averages over all, absent ones counting 0), accuracy."""
    tp = np.diag(confusion).astype(np.float64)
    union = confusion.sum(axis=0) + confusion.sum(axis=1) - tp
    iou = tuple(
        None if union[c] == 0 or c == 0 else float(tp[c] / union[c]) for c in range(len(tp))
    )
    present = [value for value in iou if value is not None]
    labelled = confusion.sum()
    return SegmentationScores(
        float(np.mean(present)) if present else None,
        float(tp.sum() / labelled) if labelled else None,
        iou,
    )
