"""The evaluation's pictures, drawn with matplotlib's Agg renderer (no display, no pyplot state):
Chamfer distance per step for every method; for one window, a bird's-eye view of predicted vs
true points, the predicted range and mask images beside the true ones and, where the source has
labels, a top view of its movers with each method's points around them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
from matplotlib.figure import Figure

from pcpnet_ros.evaluation.movers import MOVER_RADIUS, near_movers
from pcpnet_ros.evaluation.scoring import WindowImages
from pcpnet_ros.range_image import reproject
from pcpnet_ros.visualize import ROW_STRETCH, colorize_range

__all__ = ["birds_eye", "chamfer_per_step", "movers", "occupancy", "range_images"]

TRUE_COLOUR = np.array([0.1, 0.55, 1.0])
PREDICTED_COLOUR = np.array([1.0, 0.4, 0.0])
"""Bird's-eye colours: true points blue, predicted orange, both (their sum, clipped) white-ish."""

OTHER_COLOUR = np.array([0.7, 0.7, 0.7])
"""Mover view: a method's points outside the movers' neighbourhood."""

MOVER_VIEW = 10.0
"""Half-width (m) of the mover view's square, centred on the window's movers' busiest square."""

DPI = 100


def _save(figure: Figure, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=DPI)
    return path


def chamfer_per_step(summary: dict[str, dict[str, dict[str, Any]]], path: Path) -> Path:
    """Mean Chamfer distance per future step of every method, full clouds and sampled side by
    side (a step undefined for a method is left out of its line); writes the PNG `path`."""
    figure = Figure(figsize=(10, 4), layout="constrained")
    for axes, metric, title in zip(
        figure.subplots(1, 2),
        ("chamfer", "chamfer_sampled"),
        ("full clouds", "sampled points"),
        strict=True,
    ):
        for method, metrics in summary.items():
            values = [np.nan if v is None else v for v in metrics[metric]["steps"]]
            axes.plot(range(1, len(values) + 1), values, marker="o", label=method)
            axes.set_xticks(range(1, len(values) + 1))
        axes.set(title=f"Chamfer distance, {title}", xlabel="future step", ylabel="m²")
        axes.grid(alpha=0.3)
        axes.legend()
    return _save(figure, path)


def occupancy(points: npt.NDArray[np.float32], extent: float, cell: float) -> npt.NDArray[np.bool_]:
    """Top-view occupancy [n, n] of the square +-extent m around the sensor in cells of `cell` m,
    x up and y left (row 0 is x = +extent)."""
    size = round(2 * extent / cell)
    rows = np.floor((extent - points[:, 0]) / cell).astype(np.intp)
    columns = np.floor((extent - points[:, 1]) / cell).astype(np.intp)
    inside = (rows >= 0) & (rows < size) & (columns >= 0) & (columns < size)
    grid = np.zeros((size, size), dtype=bool)
    grid[rows[inside], columns[inside]] = True
    return grid


def birds_eye(images: WindowImages, path: Path, extent: float = 40.0, cell: float = 0.2) -> Path:
    """Top views of each method's predicted points (orange) over the true ones (blue), one row
    per method and one column per future step; writes the PNG `path`."""
    steps = len(images.truth)
    methods = list(images.predictions)
    geometry = images.predictions[methods[0]].geometry
    figure = Figure(figsize=(3 * steps, 3 * len(methods) + 0.4), layout="constrained")
    grid = figure.subplots(len(methods), steps, squeeze=False)
    for step in range(steps):
        truth = occupancy(reproject(images.truth[step], geometry), extent, cell)
        for row, method in enumerate(methods):
            predicted = occupancy(images.predictions[method].cloud(step), extent, cell)
            rgb = truth[..., None] * TRUE_COLOUR + predicted[..., None] * PREDICTED_COLOUR
            axes = grid[row, step]
            axes.imshow(np.clip(rgb, 0.0, 1.0), extent=(extent, -extent, -extent, extent))
            axes.set_title(f"{method} t+{step + 1}", fontsize=9)
            axes.tick_params(labelsize=7)
    figure.suptitle("bird's-eye view (m): true blue, predicted orange, both white")
    return _save(figure, path)


def _mask_image(mask: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    return np.repeat(mask, ROW_STRETCH, axis=0)


def range_images(images: WindowImages, path: Path) -> Path:
    """For each future step the true range image and validity, then each method's predicted
    range and mask beside them (range: log colour from 1 m, black empty); writes the PNG."""
    panels = []
    for step, truth in enumerate(images.truth):
        panels.append((f"true t+{step + 1}", truth, truth > 0))
        for method, prediction in images.predictions.items():
            panels.append((f"{method} t+{step + 1}", prediction.range[step], prediction.mask[step]))
    figure = Figure(figsize=(18, 0.9 * len(panels)), layout="constrained")
    grid = figure.subplots(len(panels), 2, squeeze=False)
    for (title, ranges, mask), (left, right) in zip(panels, grid, strict=True):
        left.imshow(np.asarray(colorize_range(ranges)), aspect="auto", interpolation="nearest")
        stretched = np.repeat(mask, ROW_STRETCH, axis=0)
        right.imshow(stretched, aspect="auto", cmap="gray", vmin=0, vmax=1, interpolation="nearest")
        left.set_title(f"{title}: range", fontsize=8, loc="left")
        right.set_title(f"{title}: mask", fontsize=8, loc="left")
        left.set_axis_off()
        right.set_axis_off()
    return _save(figure, path)


def movers(images: WindowImages, path: Path) -> Path:
    """Top views of the window's true mover points (blue) and each method's predicted points,
    orange within MOVER_RADIUS of them (the mover Chamfer distance's neighbourhood), grey
    elsewhere, one row per method and one column per future step (x up, y left), over the
    square of MOVER_VIEW around the mean of the mover points in the grid cell of that size that
    holds most of them (the busiest mover); writes the PNG `path`."""
    assert images.movers is not None  # write_report draws it only for a labelled window
    methods = list(images.predictions)
    geometry = images.predictions[methods[0]].geometry
    truth = [
        reproject(np.where(mask, ranges, np.float32(0.0)), geometry).astype(np.float64)
        for mask, ranges in zip(images.movers, images.truth, strict=True)
    ]
    xy = np.concatenate(truth)[:, :2]
    cells = np.floor(xy / (2 * MOVER_VIEW)).astype(np.int64)
    found, counts = np.unique(cells, axis=0, return_counts=True)
    centre = xy[np.all(cells == found[np.argmax(counts)], axis=1)].mean(axis=0)
    half = MOVER_VIEW
    figure = Figure(figsize=(3 * len(truth), 3 * len(methods) + 0.4), layout="constrained")
    grid = figure.subplots(len(methods), len(truth), squeeze=False)
    for step, movers_points in enumerate(truth):
        for row, method in enumerate(methods):
            predicted = images.predictions[method].cloud(step).astype(np.float64)
            shown = np.all(np.abs(predicted[:, :2] - centre) <= half, axis=1)
            predicted = predicted[shown]
            near = np.isfinite(near_movers(movers_points, predicted, MOVER_RADIUS))
            axes = grid[row, step]
            for points, colour in (
                (predicted[~near], OTHER_COLOUR),
                (predicted[near], PREDICTED_COLOUR),
                (movers_points, TRUE_COLOUR),
            ):
                axes.scatter(points[:, 1], points[:, 0], s=2, color=colour, alpha=0.6, lw=0)
            axes.set_xlim(centre[1] + half, centre[1] - half)
            axes.set_ylim(centre[0] - half, centre[0] + half)
            axes.set_aspect("equal")
            axes.set_title(f"{method} t+{step + 1}", fontsize=9)
            axes.tick_params(labelsize=7)
    figure.suptitle(
        f"movers (m): true blue, predicted within {MOVER_RADIUS:g} m orange, other predicted grey"
    )
    return _save(figure, path)
