"""Scores on moving objects: how well a method predicts what the true future scans label as a
moving class (SemanticKITTI's moving-car, moving-person, ...), where the source has labels.

Mover pixels of step k are the pixels of the true future range image k whose winning point
(the nearest, as the range image keeps it) has a moving label (`EvaluationWindow.future_movers`,
`labels.moving_pixels`). Per step:

- `mover_range_median`: the median of |predicted - true range| over the mover pixels the method
  keeps (predicts a point at); None when it keeps none;
- `mover_range_within`: the share of all mover pixels kept with an error of at most
  RANGE_TOLERANCE (a dropped pixel is a miss);
- `mover_chamfer`: the Chamfer distance of the movers' neighbourhood (`mover_chamfer`).

Each is None at a step whose true scan has no mover pixel; the table counts such windows.
"""

from __future__ import annotations

import itertools

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

from pcpnet_ros.range_image import SensorGeometry, reproject

__all__ = [
    "MOVER_METRICS",
    "MOVER_RADIUS",
    "RANGE_TOLERANCE",
    "mover_chamfer",
    "mover_scores",
    "near_movers",
]

MOVER_METRICS = ("mover_range_median", "mover_range_within", "mover_chamfer")
"""Names of the per-step mover metrics, in the order tables list them."""

MOVER_RADIUS = 2.0
"""R (m): the predicted points within R of a true mover point are its neighbourhood, and a
nearest distance counts at most R (a mover with nothing predicted near it costs R^2)."""

RANGE_TOLERANCE = 0.5
"""Range error (m) up to which a mover pixel counts as predicted (`mover_range_within`)."""

_NEIGHBOUR_CELLS = np.array(list(itertools.product((-1, 0, 1), repeat=3)), dtype=np.int64)
"""Offsets of a grid cell's 27 neighbours, itself included."""


def near_movers(
    movers: npt.NDArray[np.float64], predicted: npt.NDArray[np.float64], radius: float
) -> npt.NDArray[np.float64]:
    """Distance (m) from each predicted point (N, 3) to the nearest true mover point (M, 3), inf
    where that is beyond `radius` (everywhere when there is no mover point). Only points in the
    cells of side `radius` around the movers' cells are queried: the others are farther."""
    distances = np.full(len(predicted), np.inf)
    if not len(movers) or not len(predicted):
        return distances
    mover_cells = np.floor(movers / radius).astype(np.int64)
    cells = np.floor(predicted / radius).astype(np.int64)
    low = np.minimum(mover_cells.min(axis=0), cells.min(axis=0)) - 1
    shape = np.maximum(mover_cells.max(axis=0), cells.max(axis=0)) - low + 2
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    occupied = np.unique((mover_cells - low) @ strides)
    around = np.unique(occupied[:, None] + _NEIGHBOUR_CELLS @ strides)
    (candidates,) = np.nonzero(np.isin((cells - low) @ strides, around))
    tree = cKDTree(movers)
    found, _ = tree.query(predicted[candidates], k=1, distance_upper_bound=radius, workers=-1)
    distances[candidates] = found
    return distances


def mover_chamfer(
    movers: npt.ArrayLike,
    truth: npt.ArrayLike,
    predicted: npt.ArrayLike,
    radius: float = MOVER_RADIUS,
) -> float | None:
    """Chamfer distance (m^2) around the movers: the true movers' points P (M, 3), part of the
    true cloud (T, 3), against the predicted points (N, 3) in their neighbourhood Q (those within
    `radius` of some point of P). The mean over P of the squared distance to the nearest of Q,
    at most radius^2, plus the mean over Q of the squared distance to the nearest true point
    (of the whole cloud, so the road beside a mover predicted right costs nothing; at most
    radius^2, a point of P being that close); an empty Q costs radius^2 on both sides, so the
    value lies in [0, 2 radius^2]. None when P is empty.

    It is the paper's Chamfer distance with each half restricted to the movers: the true points
    to the movers, the predicted ones to those near them (the others are matched to the rest of
    the scene). Capping at radius^2 loses nothing: a point of P farther than `radius` from every
    predicted point has none of Q nearer either."""
    mover_points = np.asarray(movers, dtype=np.float64).reshape(-1, 3)
    true_points = np.asarray(truth, dtype=np.float64).reshape(-1, 3)
    cloud = np.asarray(predicted, dtype=np.float64).reshape(-1, 3)
    if not len(mover_points):
        return None
    squared_radius = radius * radius
    near = cloud[np.isfinite(near_movers(mover_points, cloud, radius))]
    if not len(near):
        return 2.0 * squared_radius
    nearest_truth, _ = cKDTree(true_points).query(near, k=1, workers=-1)
    nearest_prediction, _ = cKDTree(near).query(mover_points, k=1, workers=-1)
    forward = np.mean(np.minimum(np.square(nearest_prediction), squared_radius))
    return float(forward + np.mean(np.square(nearest_truth)))


def _range_errors(
    truth: npt.NDArray[np.float32],
    movers: npt.NDArray[np.bool_],
    predicted: npt.NDArray[np.float32],
) -> tuple[float | None, float | None]:
    """(median error over the kept mover pixels, share of mover pixels within RANGE_TOLERANCE)
    of one step's range images [H, W]."""
    count = int(np.count_nonzero(movers))
    if not count:
        return None, None
    kept = movers & (predicted > 0)
    errors = np.abs(predicted[kept] - truth[kept])
    median = float(np.median(errors)) if len(errors) else None
    return median, float(np.count_nonzero(errors <= RANGE_TOLERANCE) / count)


def mover_scores(
    truth: npt.NDArray[np.float32],
    movers: npt.NDArray[np.bool_],
    predicted: npt.NDArray[np.float32],
    geometry: SensorGeometry,
) -> dict[str, tuple[float | None, ...]]:
    """MOVER_METRICS of F predicted range images [F, H, W] (kept pixels > 0) against the true
    ones and their mover pixels, each [F, H, W]."""
    values: dict[str, list[float | None]] = {name: [] for name in MOVER_METRICS}
    for true_range, mask, ranges in zip(truth, movers, predicted, strict=True):
        median, within = _range_errors(true_range, mask, ranges)
        values["mover_range_median"].append(median)
        values["mover_range_within"].append(within)
        points = reproject(np.where(mask, true_range, np.float32(0.0)), geometry)
        cloud = reproject(ranges, geometry)
        values["mover_chamfer"].append(
            mover_chamfer(points, reproject(true_range, geometry), cloud)
        )
    return {name: tuple(value) for name, value in values.items()}
